# python -m experiments.protocol (the module's docstring lists its arguments)
defaults:
  - protocol_schema
  - tool
  - override hydra/job_logging: stdout
  - _self_
