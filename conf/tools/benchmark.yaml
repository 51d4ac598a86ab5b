# python -m experiments.benchmark [quick=true] [json=PATH] [settings=[pendulum]] [seeds=[10]] [skip=[memory]] ...
defaults:
  - benchmark_schema
  - tool
  - override hydra/job_logging: stdout
  - _self_
