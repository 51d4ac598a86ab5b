# @package _global_
# As classical_ft, plus the residual-input cross-correlation term (model.terms; docs/extending.md),
# weight 1: the loss sees the input-driven part of the error.
# python -m experiments.run +experiment=classical_xcorr   (the run records experiment: classical_xcorr)
defaults:
  - override /model/lift: dictionary
  - override /model/readout: linear
  - override /model/operator: free
experiment: classical_xcorr
model:
  name: classical_xcorr
  k_m: 20
  operator:
    start: classical
  terms:
    input_correlation:
      _target_: tcblran_jax.pieces.InputCorrelation
      weight: 1.0
train:
  lr: 0.001
  weight_decay: 0.0
  early_stopping: true
