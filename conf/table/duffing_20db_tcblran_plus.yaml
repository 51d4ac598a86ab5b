# @package _global_
# Paper Table I, column duffing / 20db / tcblran_plus: the tcblran column's values.
defaults:
  - duffing_20db_tcblran
  - _self_

table:
  column: duffing_20db_tcblran_plus
