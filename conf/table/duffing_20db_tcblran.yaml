# @package _global_
# Paper Table I, column duffing / 20db / tcblran.
table:
  column: duffing_20db_tcblran
model:
  hidden: 128
  latent_dim: 12
  k_m: 12
  k_tm: 2
  gamma_id: 1.0
  gamma_fwd: 2.0
  gamma_tc: 0.5
train:
  batch_size: 32
  weight_decay: 1.0
