# python -m experiments.data_seeds (the module's docstring lists its arguments)
defaults:
  - data_seeds_schema
  - tool
  - override hydra/job_logging: stdout
  - _self_
