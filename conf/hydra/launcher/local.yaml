# The SLURM launcher's machinery (submitit) with its local executor: each job a process on this
# machine, with submitit's timeout signal, checkpoint and requeue (up to 3 times).
#   python -m experiments.run -m run.resume=true hydra/launcher=local ...
defaults:
  - submitit_local

timeout_min: 60
