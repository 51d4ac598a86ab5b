# python -m experiments.control run_dir=RUN control=track|regulate [control.horizon=20 ...]
# Writes control.json, control.md and closed_loop.png/.pdf into `out` (default RUN/control_TASK).
defaults:
  - control_schema
  - control: track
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
