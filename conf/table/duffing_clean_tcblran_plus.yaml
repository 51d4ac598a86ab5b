# @package _global_
# Paper Table I, column duffing / clean / tcblran_plus: the tcblran column's values.
defaults:
  - duffing_clean_tcblran
  - _self_

table:
  column: duffing_clean_tcblran_plus
