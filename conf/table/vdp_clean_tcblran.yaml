# @package _global_
# Paper Table I, column vdp / clean / tcblran.
table:
  column: vdp_clean_tcblran
model:
  hidden: 192
  latent_dim: 12
  k_m: 32
  k_tm: 2
  gamma_id: 1.0
  gamma_fwd: 1.0
  gamma_tc: 0.01
train:
  batch_size: 64
  weight_decay: 1.0
