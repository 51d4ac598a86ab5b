# @package _global_
# Evaluate (and save) an exponential moving average of the parameters, decay 0.99 per optimiser step
# (an average over about the last 100 steps; docs/method.md §7), a candidate of the fidelity protocol.
# python -m experiments.run +experiment=ema   (the run records experiment: ema)
experiment: ema
train:
  ema_decay: 0.99
