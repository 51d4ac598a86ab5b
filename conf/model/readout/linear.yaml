# A linear readout y = z C + c (model/readout=linear), started from the dictionary lift's classical
# readout of its state coordinates (start: classical), a least-squares fit (lstsq) or zero.
_target_: tcblran_jax.pieces.LinearReadout
start: classical
ridge: 1.0e-6
