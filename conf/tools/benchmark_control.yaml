# python -m experiments.benchmark_control run_dir=RUN [json=PATH]
defaults:
  - benchmark_control_schema
  - tool
  - override hydra/job_logging: stdout
  - _self_
