# @package _global_
# Paper Table I, column pendulum / 20db / tcblran_plus: the tcblran column's values.
defaults:
  - pendulum_20db_tcblran
  - _self_

table:
  column: pendulum_20db_tcblran_plus
