# @package _global_
# Start from the classical solution, keep only what validation confirms (docs/control_learning.md):
# EDMDc's cross-validated dictionary beside the learned features, a linear readout and free operators,
# all started from the EDMDc fit (the learned part at zero), fine-tuned on a 20-step prediction loss
# (the MPC's horizon) at a small learning rate without weight decay, the epoch kept by early stopping.
# python -m experiments.run +experiment=classical_ft   (the run records experiment: classical_ft)
defaults:
  - override /model/lift: dictionary
  - override /model/readout: linear
  - override /model/operator: free
experiment: classical_ft
model:
  name: classical_ft
  k_m: 20
  operator:
    start: classical
train:
  lr: 0.001
  weight_decay: 0.0
  early_stopping: true
