# SLURM through submitit (pip install 'tcblran-jax[slurm]'):
#   python -m experiments.reproduce hydra/launcher=slurm hydra.launcher.partition=YOUR_PARTITION
# Each grid cell is one job. A job that is preempted or reaches its time limit checkpoints (USR2),
# is requeued (up to max_num_timeout times) and resumes from its checkpoints (reproduce passes
# run.resume=true; pass it yourself to `experiments.run -m`). The same code path runs locally
# with hydra/launcher=local.
defaults:
  - submitit_slurm

timeout_min: 60
max_num_timeout: 3
cpus_per_task: 4
gpus_per_node: 0
tasks_per_node: 1
mem_gb: 8
nodes: 1
array_parallelism: 12
