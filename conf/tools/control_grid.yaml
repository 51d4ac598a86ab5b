# python -m experiments.control_grid [out=results/control train=false control.seeds=3 systems=[pendulum] ...]
defaults:
  - control_grid_schema
  - tool
  - override hydra/job_logging: stdout
  - _self_
