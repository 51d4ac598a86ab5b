# @package _global_
# EDMD in the loop: the classical dictionary beside the learned features, a linear readout from the
# classical one, and A~, B~_i by ridge least squares on every batch (the lift trained through the
# fit), refitted on all the training data at the end; 20-step loss, early stopping.
# python -m experiments.run +experiment=classical_lstsq   (the run records experiment: classical_lstsq)
defaults:
  - override /model/lift: dictionary
  - override /model/readout: linear
  - override /model/operator: lstsq
experiment: classical_lstsq
model:
  name: classical_lstsq
  k_m: 20
  operator:
    ridge: 1.0e-4
train:
  lr: 0.001
  weight_decay: 0.0
  early_stopping: true
