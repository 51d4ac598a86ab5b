"""Studies of finished runs: grid reports, figures, the evaluation-time ablation and tables over data seeds.

Reads run folders written by `tcblran_jax.run`; the core library never imports this package."""
