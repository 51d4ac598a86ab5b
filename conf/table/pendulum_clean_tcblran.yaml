# @package _global_
# Paper Table I, column pendulum / clean / tcblran.
table:
  column: pendulum_clean_tcblran
model:
  hidden: 128
  latent_dim: 12
  k_m: 12
  k_tm: 2
  gamma_id: 1.0
  gamma_fwd: 1.0
  gamma_tc: 2.0
train:
  batch_size: 32
  weight_decay: 0.1
