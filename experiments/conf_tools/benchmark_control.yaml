# python -m experiments.benchmark_control run_dir=RUN [json=PATH]
defaults:
  - benchmark_control_schema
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
