# Grid cells in parallel processes on this machine (hydra-joblib-launcher):
#   python -m experiments.reproduce hydra/launcher=parallel
# Each job takes host_devices / n_jobs of XLA's host devices for its seed mesh (experiments.run),
# so the jobs share the cores instead of each sharding its seeds over all of them.
defaults:
  - joblib

n_jobs: 2
