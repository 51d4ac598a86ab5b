# EDMDc's classical dictionary beside the learned features (model/lift=dictionary; docs/extending.md):
# a constant, the measurement's principal coordinates (the state-inclusive lift of Korda and Mezic)
# and their monomials, then model.latent_dim learned features. rank and degree null: the classical
# peer's cross-validated choice on the training data.
_target_: tcblran_jax.pieces.DictionaryLift
rank: null
degree: null
constant: true
learned: true
classical: edmdc  # or bilinear_edmd: whose dictionary (and fit) to take
