"""Ridge least squares by the normal equations, in JAX (differentiable, jittable)."""

from __future__ import annotations

import jax.numpy as jnp


def ridge_solve(x, y, ridge: float, weights=None):
    """`W (p, q)` minimising `sum_t w_t ||x_t W - y_t||^2 + ridge * s ||W||^2` for `x (T, p)`, `y (T, q)`,
    with `s = tr(X^T diag(w) X) / p` the mean eigenvalue of the Gram matrix (a relative ridge: the
    answer does not change with the scale of `x`). `weights (T,)` default 1 (0 drops a row)."""
    xw = x if weights is None else x * weights[:, None]
    gram = xw.T @ x
    scale = jnp.trace(gram) / gram.shape[0]
    return jnp.linalg.solve(gram + ridge * scale * jnp.eye(gram.shape[0], dtype=gram.dtype), xw.T @ y)
