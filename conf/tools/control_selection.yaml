# python -m experiments.control_selection out=SEL (the module's docstring lists its arguments)
defaults:
  - control_selection_schema
  - tool
  - override hydra/job_logging: stdout
  - _self_
