# python -m experiments.export run_dir=DIR format=npz|jax [output=PATH] [num_steps=K] [overwrite=true]
# PATH lies in no run folder but as the default DIR/model.npz (or model.jax and its .json); an
# existing file, the default's too, is replaced only with overwrite=true.
defaults:
  - export_schema
  - tool
  - override hydra/job_logging: stdout
  - _self_
