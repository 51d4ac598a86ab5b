# python -m experiments.control_grid [out=results/control train=false control.seeds=3 systems=[pendulum] ...]
defaults:
  - control_grid_schema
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
