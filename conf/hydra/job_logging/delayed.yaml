# Hydra's default job logging (the console, and the job log ${hydra.job.name}.log in the run's
# folder), but the log file is opened at its first line, not at the job's start: nothing is logged
# before the run owns its folder, so a process refused there neither creates nor appends to it.
# experiments.run and experiments.reproduce use it (conf/config.yaml).
defaults:
  - default
  - _self_

handlers:
  file:
    delay: true
