# python -m experiments.beyond (the module's docstring lists its arguments)
defaults:
  - beyond_schema
  - tool
  - override hydra/job_logging: stdout
  - _self_
