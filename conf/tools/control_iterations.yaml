# python -m experiments.control_iterations 'runs=[RUN,...]' [out=PATH iterations=[1,2,3,5]]
defaults:
  - control_iterations_schema
  - tool
  - override hydra/job_logging: stdout
  - _self_
