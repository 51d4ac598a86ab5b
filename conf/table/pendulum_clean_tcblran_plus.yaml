# @package _global_
# Paper Table I, column pendulum / clean / tcblran_plus: the tcblran column's values.
defaults:
  - pendulum_clean_tcblran
  - _self_

table:
  column: pendulum_clean_tcblran_plus
