# @package _global_
# Metrics also to Weights & Biases, with the run's config and, at the end, its test errors; offline
# under wandb/ (upload with `wandb sync`), or online with run.wandb_mode=online:
#   python -m experiments.run +logger=wandb
run:
  loggers: [jsonl, wandb]
