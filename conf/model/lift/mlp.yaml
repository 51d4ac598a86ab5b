# The paper's encoder: model.latent_dim learned features, an MLP of the scaled measurement (model/lift=mlp).
_target_: tcblran_jax.pieces.MLPLift
