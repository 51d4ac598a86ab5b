# SLURM through submitit: `pip install hydra-submitit-launcher`, then
#   python -m experiments.reproduce hydra/launcher=slurm hydra.launcher.partition=YOUR_PARTITION
# Each grid point becomes one job; every job resumes from its own checkpoints if it is requeued.
defaults:
  - submitit_slurm

timeout_min: 60
cpus_per_task: 4
gpus_per_node: 0
tasks_per_node: 1
mem_gb: 8
nodes: 1
array_parallelism: 12
