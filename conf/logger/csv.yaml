# @package _global_
# Metrics also to csv (beside metrics.jsonl): python -m experiments.run +logger=csv
run:
  loggers: [jsonl, csv]
