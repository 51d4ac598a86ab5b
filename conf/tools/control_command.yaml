# python -m experiments.control run_dir=RUN control=track|regulate [control.horizon=20 ...]
# Writes control.json, control.md and closed_loop.png/.pdf into `out` (default RUN/control_TASK).
defaults:
  - control_schema
  - control: track
  - tool
  - override hydra/job_logging: stdout
  - _self_
