# @package _global_
# Paper Table I, column vdp / clean / tcblran_plus: the tcblran column's values.
defaults:
  - vdp_clean_tcblran
  - _self_

table:
  column: vdp_clean_tcblran_plus
