"""Extra loss terms (`model.terms.NAME`), each added to the paper's loss with its `weight`.

- `InputCorrelation`: the input-driven part of the prediction error. A model whose response to the
  input is right leaves k-step errors that are uncorrelated with the inputs that drove them; the
  term is the squared cross-covariance of each k-step error with the inputs of steps 0..k-1,
  normalised by the inputs' variance, averaged over k (the residual-input cross-correlation test of
  prediction-error identification, Ljung 1999, section 16.6, made a loss). A loss dominated by the
  unforced motion barely sees a wrong input response; this term sees nothing else.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from tcblran_jax.pieces.base import Term


@dataclasses.dataclass(frozen=True)
class InputCorrelation(Term):
    """`1/2 mean_{k=1..k_m} sum_{j<k} ||cov(e_k, u_j)||^2 / var(u)` over the batch's windows, with
    `e_k = y_hat_k - y_k` the k-step error (masked terms dropped)."""

    weight: float = 1.0

    def __post_init__(self):
        if not (isinstance(self.weight, (int, float)) and self.weight >= 0):
            raise ValueError(f"weight={self.weight!r} must be >= 0")

    def __call__(self, spec, params, batch, z, y_hat):
        y, u, mask = batch
        k_m = y_hat.shape[1] - 1
        w = mask[:, 1 : k_m + 1].astype(y_hat.dtype)  # (M, k_m)
        count = jnp.maximum(jnp.sum(w, axis=0), 1.0)
        err = (y_hat[:, 1:] - y[:, 1 : k_m + 1]) * w[..., None]  # (M, k_m, n)
        du = u[:, :k_m] - jnp.mean(u[:, :k_m], axis=(0, 1), keepdims=True)  # (M, k_m, m), centred
        var = jnp.mean(jnp.square(du)) + 1e-12
        # cov[k, j] = sum_i err[i, k] du[i, j] / count_k: (k_m, k_m, n, m); only j < k drove e_k
        cov = jnp.einsum("ikn,ijm->kjnm", err, du) / count[:, None, None, None]
        causal = (jnp.arange(k_m)[None, :] < jnp.arange(1, k_m + 1)[:, None]).astype(cov.dtype)
        return 0.5 * jnp.mean(jnp.sum(jnp.square(cov) * causal[..., None, None], axis=(1, 2, 3))) / var
