# @package _global_
# The control data regime (docs/control.md): inputs up to |u| <= 1 and 256 training samples, where
# the paper's |u| <= 0.15 and 32 samples leave the input's effect poorly identified.
# python -m experiments.run +experiment=control_data   (the run records experiment: control_data)
experiment: control_data
system:
  u_max: 1.0
  n_train: 256
