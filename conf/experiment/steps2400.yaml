# @package _global_
# Train for 2400 optimiser steps (4x the paper's 600 epochs where an epoch is one step).
# python -m experiments.run +experiment=steps2400   (the run records experiment: steps2400)
experiment: steps2400
train:
  steps: 2400
