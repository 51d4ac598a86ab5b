# @package _global_
# Metrics also to Weights & Biases, offline, under wandb/ (upload with `wandb sync`):
#   python -m experiments.run +logger=wandb
run:
  loggers: [jsonl, wandb]
