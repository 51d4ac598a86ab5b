# python -m experiments.ablate (the module's docstring lists its arguments)
defaults:
  - ablate_schema
  - tool
  - override hydra/job_logging: stdout
  - _self_
