"""The tcBLRAN losses (docs/method.md §7): identity, forward and temporal consistency, with masks."""

from __future__ import annotations

import dataclasses
import itertools
import math

import jax
import jax.numpy as jnp

from tcblran_jax import model as model_lib
from tcblran_jax.windows import Windows


@dataclasses.dataclass(frozen=True)
class LossWeights:
    k_m: int = 12
    k_tm: int = 2
    gamma_id: float = 1.0
    gamma_fwd: float = 1.0
    gamma_tc: float = 2.0
    gamma_stab: float = 0.0  # latent stability penalty (0: off, the paper's loss)
    stab_radius: float = 1.0
    u_bound: float = 0.15  # the penalty checks u in {-u_bound, 0, u_bound}^m's corners and centre
    gamma_ed: float = 0.0  # encode-decode consistency on rollout latents (0: off, the paper's loss)
    terms: tuple = ()  # extra terms `((name, pieces.Term), ...)`, each added with its own weight

    @property
    def horizon(self) -> int:
        return max(self.k_m, self.k_tm)


def _safe_mean(total, count):
    return jnp.where(count > 0, total / jnp.maximum(count, 1), 0.0)


def identity_loss(y_hat, y):
    """`1/(2M) sum_j ||y_hat_j0 - y_j0||^2` for `y_hat, y (M, K+1, n)`."""
    return 0.5 * jnp.mean(jnp.sum(jnp.square(y_hat[:, 0] - y[:, 0]), axis=-1))


def forward_loss(y_hat, y, mask, k_m: int):
    """`1/(2 k_m) sum_{k=1..k_m} mean_j ||y_hat_jk - y_jk||^2`, means over unmasked terms only."""
    err = jnp.sum(jnp.square(y_hat[:, 1 : k_m + 1] - y[:, 1 : k_m + 1]), axis=-1)  # (M, k_m)
    w = mask[:, 1 : k_m + 1].astype(err.dtype)
    count = jnp.sum(w, axis=0)
    per_k = _safe_mean(jnp.sum(err * w, axis=0), count)
    return 0.5 * _safe_mean(jnp.sum(per_k), jnp.sum(count > 0))


def consistency_loss(z, mask, k_tm: int):
    """Temporal consistency (paper Eq. pc_loss) for latent rollouts `z (M, K+1, N_l)`.

    `L_k = mean_{p=q..M-1} ||z_p^(k) - z_{p-q}^(k+q)||^2`, `L_q = mean_{k=1..k_tm-q} L_k`,
    `L_tc = 1/2 mean_{q=1..k_tm-1} L_q`; a vmap over the offsets q; masked targets drop out.
    """
    if k_tm < 2:
        return jnp.zeros((), z.dtype)
    num = z.shape[0]
    ks = jnp.arange(1, k_tm)  # static length k_tm - 1; entries with k > k_tm - q are masked

    def per_offset(q):
        p = jnp.arange(num)
        earlier = z[jnp.clip(p - q, 0)][:, jnp.clip(ks + q, max=z.shape[1] - 1)]  # z_{p-q}^(k+q)
        err = jnp.sum(jnp.square(z[:, ks] - earlier), axis=-1)  # (M, k_tm - 1)
        w = ((p >= q)[:, None] & (ks <= k_tm - q)[None, :] & mask[:, ks]).astype(err.dtype)
        count = jnp.sum(w, axis=0)
        per_k = _safe_mean(jnp.sum(err * w, axis=0), count)
        return _safe_mean(jnp.sum(per_k), jnp.sum(count > 0)), jnp.any(count > 0)

    l_q, has_terms = jax.vmap(per_offset)(jnp.arange(1, k_tm))
    return 0.5 * _safe_mean(jnp.sum(l_q), jnp.sum(has_terms))


def stability_penalty(params, u_bound: float, radius: float):
    """`sum_u relu(||A~ + sum_i B~_i u_i||_2 - radius)^2` over u = 0 and the corners of the input box."""
    m = params["B"].shape[0]
    corners = jnp.array(list(itertools.product((-1.0, 1.0), repeat=m)), params["A"].dtype) * u_bound
    us = jnp.concatenate([jnp.zeros((1, m), corners.dtype), corners])
    mats = params["A"][None] + jnp.einsum("cm,mij->cij", us, params["B"])
    norms = jax.vmap(spectral_norm)(mats)
    return jnp.sum(jnp.square(jax.nn.relu(norms - radius)))


def spectral_norm(mat, iterations: int = 50):
    """Largest singular value by power iteration on `mat^T mat` (matmuls only).

    Avoids the LAPACK SVD, whose batched custom call deadlocked when seeds ran on two XLA:CPU
    host devices at once.
    """
    gram = mat.T @ mat
    v = jnp.zeros_like(mat[0]) + 1.0 / math.sqrt(mat.shape[1])  # derived from mat: same sharding type

    def body(_, v):
        w = gram @ v
        return w / jnp.maximum(jnp.linalg.norm(w), 1e-30)

    v = jax.lax.fori_loop(0, iterations, body, v)
    return jnp.linalg.norm(mat @ v)


def total_loss(spec: model_lib.ModelSpec, params, batch: Windows, weights: LossWeights, tc_on=True):
    """`gamma_id L_id + gamma_fwd L_fwd + gamma_tc L_tc` on a batch of windows (plus the optional
    penalties and `weights.terms`).

    `batch.y (M, K+1, n)`, `batch.u (M, K, m)`, `batch.mask (M, K+1)` with K the horizon.
    Returns `(loss, {"loss/id", "loss/fwd", "loss/tc", ...})`; `tc_on` gates the consistency term.
    """
    y, u, mask = batch
    z0 = model_lib.encode(spec, params, y[:, 0])
    # the operators this batch's rollout uses: the parameters' own, or (a least-squares operator) a fit
    params = spec.operator.for_batch(spec, params, lambda ys: model_lib.encode(spec, params, ys), batch)
    z = model_lib.latent_rollout(spec, params, z0, u[:, : weights.horizon])
    y_hat = model_lib.decode(spec, params, z[:, : weights.k_m + 1])
    l_id = identity_loss(y_hat, y)
    l_fwd = forward_loss(y_hat, y, mask, weights.k_m)
    l_tc = consistency_loss(z, mask, weights.k_tm)
    gamma_tc = jnp.where(tc_on, weights.gamma_tc, 0.0)
    loss = weights.gamma_id * l_id + weights.gamma_fwd * l_fwd + gamma_tc * l_tc
    terms = {"loss/id": l_id, "loss/fwd": l_fwd, "loss/tc": l_tc}
    if weights.gamma_stab > 0:  # static: the paper's loss is traced without it
        terms["loss/stab"] = stability_penalty(params, weights.u_bound, weights.stab_radius)
        loss = loss + weights.gamma_stab * terms["loss/stab"]
    if weights.gamma_ed > 0:  # static, as gamma_stab: an encoder that inverts the decoder on the rollout
        z_re = model_lib.encode(spec, params, y_hat)
        # `forward_loss`'s masked mean over the rollout steps k = 1..k_m, on latents:
        # 1/2 mean ||encode(decode(z_k)) - z_k||^2
        terms["loss/ed"] = forward_loss(z_re, z[:, : weights.k_m + 1], mask, weights.k_m)
        loss = loss + weights.gamma_ed * terms["loss/ed"]
    for name, term in weights.terms:
        terms[f"loss/{name}"] = term(spec, params, batch, z, y_hat)
        loss = loss + term.weight * terms[f"loss/{name}"]
    return loss, terms
