# @package _global_
# Paper Table I, column pendulum / 20db / tcblran.
table:
  column: pendulum_20db_tcblran
model:
  hidden: 128
  latent_dim: 12
  k_m: 12
  k_tm: 2
  gamma_id: 1.0
  gamma_fwd: 0.5
  gamma_tc: 0.5
train:
  batch_size: 32
  weight_decay: 1.0
