# python -m experiments.export run_dir=DIR format=npz|jax [output=PATH] [num_steps=K]
defaults:
  - export_schema
  - tool
  - override hydra/job_logging: stdout
  - _self_
