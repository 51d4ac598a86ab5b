# @package _global_
# The consistency term switched on at epoch 50, as in the authors' earlier code.
# python -m experiments.run +experiment=tc50   (the run records experiment: tc50)
experiment: tc50
model:
  tc_start_epoch: 50
