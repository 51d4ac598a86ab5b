# @package _global_
# Paper Table I, column vdp / 20db / tcblran_plus: the tcblran column's values.
defaults:
  - vdp_20db_tcblran
  - _self_

table:
  column: vdp_20db_tcblran_plus
