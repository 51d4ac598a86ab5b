# @package _global_
# Encode-decode consistency on the rollout latents, 1/2 mean ||encode(decode(z_k)) - z_k||^2
# (docs/method.md §7), a candidate of the fidelity protocol.
# python -m experiments.run +experiment=ed   (the run records experiment: ed)
experiment: ed
model:
  gamma_ed: 1.0
