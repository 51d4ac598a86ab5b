# @package _global_
# As classical_ft, with the classical dictionary alone (no learned features) and only the input's
# B~_i learned: the multi-step fit of the input response, from EDMDc's.
# python -m experiments.run +experiment=classical_b   (the run records experiment: classical_b)
defaults:
  - override /model/lift: dictionary
  - override /model/readout: linear
  - override /model/operator: free
experiment: classical_b
model:
  name: classical_b
  k_m: 20
  lift:
    learned: false
  operator:
    start: classical
    learn: input
train:
  lr: 0.001
  weight_decay: 0.0
  early_stopping: true
