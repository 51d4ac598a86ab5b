# @package _global_
# Paper Table I, column vdp / 20db / blran.
table:
  column: vdp_20db_blran
model:
  hidden: 192
  latent_dim: 12
  k_m: 32
  k_tm: 2
  gamma_id: 1.0
  gamma_fwd: 1.0
  gamma_tc: 0.0
train:
  batch_size: 64
  weight_decay: 1.0
