# @package _global_
# Metrics also to tensorboard (beside metrics.jsonl): python -m experiments.run +logger=tensorboard
run:
  loggers: [jsonl, tensorboard]
