# @package _global_
# Train for 9600 optimiser steps (4x the paper's length on VdP, whose epoch is four steps).
# python -m experiments.run +experiment=steps9600   (the run records experiment: steps9600)
experiment: steps9600
train:
  steps: 9600
