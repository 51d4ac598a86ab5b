# python -m experiments.export run_dir=DIR format=npz|jax [output=PATH] [num_steps=K]
defaults:
  - export_schema
  - override hydra/job_logging: stdout
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job_logging:
    loggers:
      jax._src.xla_bridge:
        level: WARNING
