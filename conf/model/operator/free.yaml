# Free A~, B~_i learned by gradient descent (model/operator=free), from the paper's init (start: random)
# or from the dictionary lift's classical operators (start: classical).
_target_: tcblran_jax.pieces.FreeOperator
start: random
