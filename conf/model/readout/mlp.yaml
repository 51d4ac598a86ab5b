# The paper's decoder (model/readout=mlp).
_target_: tcblran_jax.pieces.MLPReadout
