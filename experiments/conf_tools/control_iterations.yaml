# python -m experiments.control_iterations 'runs=[RUN,...]' [out=PATH iterations=[1,2,3,5]]
defaults:
  - control_iterations_schema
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
