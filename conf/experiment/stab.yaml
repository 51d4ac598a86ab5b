# @package _global_
# A latent stability penalty on ||A~ + B~ u||_2 over the input box (the ablation's training option).
# python -m experiments.run +experiment=stab   (the run records experiment: stab)
experiment: stab
model:
  gamma_stab: 1.0
