# Grid cells as Ray tasks (hydra-ray-launcher; pip install 'tcblran-jax[ray]'):
#   python -m experiments.reproduce hydra/launcher=ray_local
# Without an address it starts a Ray cluster on this machine for the sweep; to use a running cluster
# pass hydra.launcher.ray.init.address=auto. Each job asks Ray for remote.num_cpus cores, and its seed
# mesh gets that share of XLA's host devices (experiments.run), so the jobs share the cores.
defaults:
  - ray

ray:
  init:
    include_dashboard: false
  remote:
    num_cpus: 1
