# @package _global_
# The paper's tcBLRAN with the losses that see the input: the forward loss over the MPC's horizon
# (k_m = 20, multiple shooting over every window) and the residual-input cross-correlation term.
# python -m experiments.run +experiment=tcblran_h20   (the run records experiment: tcblran_h20)
experiment: tcblran_h20
model:
  name: tcblran_h20
  k_m: 20
  terms:
    input_correlation:
      _target_: tcblran_jax.pieces.InputCorrelation
      weight: 1.0
