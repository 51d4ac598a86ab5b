"""Losses: identity, forward and temporal-consistency terms against literal loops over the formulas of docs/method.md §7."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tcblran_jax import losses as losses_lib
from tcblran_jax import model as model_lib
from tcblran_jax.windows import Windows
from tcblran_jax.losses import LossWeights, consistency_loss, forward_loss, identity_loss, total_loss


# jitted once per shape: far cheaper than op-by-op dispatch of every small op
identity_loss = jax.jit(identity_loss)
forward_loss = jax.jit(forward_loss, static_argnums=3)
consistency_loss = jax.jit(consistency_loss, static_argnums=2)
total_loss = jax.jit(total_loss, static_argnums=(0, 3))


# ------------------------------------------------- the formulas, written as loops


def _sq(a, b):
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    return float(np.sum(d * d))


def _mean(values):
    return sum(values) / len(values)


def ref_identity(y_hat, y):
    """L_id = 1/(2M) sum_j ||Psi_d(z_j) - x_{n+j}||^2."""
    m = y.shape[0]
    total = 0.0
    for j in range(m):
        total += _sq(y_hat[j, 0], y[j, 0])
    return total / (2 * m)


def ref_forward(y_hat, y, mask, k_m):
    """L_fwd = 1/(2 k_m) sum_{k=1..k_m} mean_j ||Psi_d(z_j^(k)) - x_{n+j+k}||^2, masked terms removed
    and every mean over the terms that remain."""
    per_k = []
    for k in range(1, k_m + 1):
        terms = []
        for j in range(y.shape[0]):
            if mask[j, k]:
                terms.append(_sq(y_hat[j, k], y[j, k]))
        if terms:
            per_k.append(_mean(terms))
    return 0.5 * _mean(per_k) if per_k else 0.0


def ref_consistency(z, mask, k_tm):
    """L_k = 1/(M-q) sum_{p=q..M-1} ||z_p^(k) - z_{p-q}^(k+q)||^2, L_q = 1/(k_tm-q) sum_{k=1..k_tm-q} L_k,
    L_tc = 1/(2(k_tm-1)) sum_{q=1..k_tm-1} L_q; a term whose target time (n+p+k) is past the data drops out."""
    m = z.shape[0]
    l_q = []
    for q in range(1, k_tm):
        l_k = []
        for k in range(1, k_tm - q + 1):
            terms = []
            for p in range(q, m):
                if mask[p, k]:
                    terms.append(_sq(z[p, k], z[p - q, k + q]))
            if terms:
                l_k.append(_mean(terms))
        if l_k:
            l_q.append(_mean(l_k))
    return 0.5 * _mean(l_q) if l_q else 0.0


def _mask(m, horizon, remaining):
    """mask[j, k]: the target time n + j + k lies inside the data, i.e. j + k < remaining."""
    j = np.arange(m)[:, None]
    k = np.arange(horizon + 1)[None, :]
    return (j + k) < remaining


def _inputs(seed, m=6, horizon=5, n=3, n_l=4):
    rng = np.random.default_rng(seed)
    y_hat = rng.normal(size=(m, horizon + 1, n)).astype(np.float32)
    y = rng.normal(size=(m, horizon + 1, n)).astype(np.float32)
    z = rng.normal(size=(m, horizon + 1, n_l)).astype(np.float32)
    return y_hat, y, z


# (batch M, k_m, k_tm, samples remaining after the batch start): some targets cut, or none
CASES = [
    (6, 4, 3, 100),  # nothing masked
    (6, 4, 3, 7),  # the last start loses its far targets
    (6, 4, 3, 6),  # the batch ends with the data: a triangle of targets is cut
    (6, 5, 4, 6),
    (8, 3, 2, 9),
    (4, 6, 3, 4),  # k_m > M: whole steps k have no target left
]


@pytest.mark.parametrize("m,k_m,k_tm,remaining", CASES)
def test_losses_match_literal_loops(m, k_m, k_tm, remaining):
    horizon = max(k_m, k_tm)
    y_hat, y, z = _inputs(m + 10 * k_m + remaining, m=m, horizon=horizon)
    mask = _mask(m, horizon, remaining)
    assert mask[:, 0].all()
    if remaining < 100:
        assert not mask.all()
    y_hat_j, y_j, z_j, mask_j = map(jnp.asarray, (y_hat, y, z, mask))
    np.testing.assert_allclose(float(identity_loss(y_hat_j, y_j)), ref_identity(y_hat, y), rtol=1e-5)
    np.testing.assert_allclose(float(forward_loss(y_hat_j, y_j, mask_j, k_m)), ref_forward(y_hat, y, mask, k_m), rtol=1e-5)
    np.testing.assert_allclose(float(consistency_loss(z_j, mask_j, k_tm)), ref_consistency(z, mask, k_tm), rtol=1e-5)


def test_masked_targets_do_not_leak_into_the_losses():
    """Garbage (huge values) at masked positions changes nothing."""
    m, k_m, k_tm = 6, 4, 3
    y_hat, y, z = _inputs(1, m=m, horizon=4)
    mask = _mask(m, 4, 6)
    y2, yh2, z2 = y.copy(), y_hat.copy(), z.copy()
    y2[~mask] = 1e6
    yh2[~mask] = -1e6
    z2[~mask] = 1e6
    for a, b in (((y_hat, y), (yh2, y2)),):
        np.testing.assert_allclose(float(forward_loss(jnp.asarray(a[0]), jnp.asarray(a[1]), jnp.asarray(mask), k_m)),
                                   float(forward_loss(jnp.asarray(b[0]), jnp.asarray(b[1]), jnp.asarray(mask), k_m)),
                                   rtol=1e-6)
    np.testing.assert_allclose(float(consistency_loss(jnp.asarray(z), jnp.asarray(mask), k_tm)),
                               float(consistency_loss(jnp.asarray(z2), jnp.asarray(mask), k_tm)), rtol=1e-6)


def test_consistency_loss_of_a_consistent_rollout_is_zero():
    """If every start's latent rollout is the same trajectory shifted (z_p^(k) = w_{p+k}), L_tc = 0."""
    m, horizon = 6, 4
    w = np.random.default_rng(0).normal(size=(m + horizon, 3)).astype(np.float32)
    z = np.stack([w[p : p + horizon + 1] for p in range(m)])
    mask = np.ones((m, horizon + 1), bool)
    assert float(consistency_loss(jnp.asarray(z), jnp.asarray(mask), 4)) == pytest.approx(0.0, abs=1e-12)
    z[2, 1] += 1.0
    assert float(consistency_loss(jnp.asarray(z), jnp.asarray(mask), 4)) > 0.01


def test_consistency_off_for_k_tm_1():
    _, _, z = _inputs(0, horizon=3)
    assert float(consistency_loss(jnp.asarray(z), jnp.ones((6, 4), bool), 1)) == 0.0


def test_consistency_loss_offset_with_no_terms_left():
    """k_tm = M (allowed: validate only asks k_tm <= batch_size) on the last block of the data: the
    offset q = M-1 has no target left (its only term, p = q, k = 1, is at time n + M). docs/method.md §7: every mean
    is over the terms that remain, so L_tc is then the mean over the offsets that keep terms, the same
    way forward_loss and L_q already drop a k with no terms."""
    m = k_tm = 3
    horizon = 3
    _, _, z = _inputs(5, m=m, horizon=horizon)
    mask = _mask(m, horizon, m)
    got = float(consistency_loss(jnp.asarray(z), jnp.asarray(mask), k_tm))
    np.testing.assert_allclose(got, ref_consistency(z, mask, k_tm), rtol=1e-5)


# ------------------------------------------------- the total loss on a model


SPEC = model_lib.ModelSpec(obs_dim=4, input_dim=1, latent_dim=3, hidden=6, depth=1)


def _batch_and_params(seed, m=5, horizon=4, remaining=6):
    rng = np.random.default_rng(seed)
    params = {
        "encoder": {"dense0": {"kernel": rng.normal(size=(4, 6)) * 0.5, "bias": rng.normal(size=6) * 0.1},
                    "dense1": {"kernel": rng.normal(size=(6, 3)) * 0.5, "bias": rng.normal(size=3) * 0.1}},
        "decoder": {"dense0": {"kernel": rng.normal(size=(3, 6)) * 0.5, "bias": rng.normal(size=6) * 0.1},
                    "dense1": {"kernel": rng.normal(size=(6, 4)) * 0.5, "bias": rng.normal(size=4) * 0.1}},
        "A": np.linalg.qr(rng.normal(size=(3, 3)))[0] * 0.97,
        "B": rng.normal(size=(1, 3, 3)) * 0.3,
    }
    params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), params)
    mask = _mask(m, horizon, remaining)
    y = rng.uniform(-1, 1, size=(m, horizon + 1, 4)).astype(np.float32) * mask[..., None]
    u = rng.uniform(-0.15, 0.15, size=(m, horizon, 1)).astype(np.float32)
    return params, Windows(y=jnp.asarray(y), u=jnp.asarray(u), mask=jnp.asarray(mask))


def _np_forward_model(params, batch, horizon):
    """Latent rollouts and decoded predictions, in NumPy float64."""
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params)

    def mlp(layers, x):
        x = np.tanh(x @ layers["dense0"]["kernel"] + layers["dense0"]["bias"])
        return x @ layers["dense1"]["kernel"] + layers["dense1"]["bias"]

    y, u = np.asarray(batch.y, np.float64), np.asarray(batch.u, np.float64)
    zs = []
    for j in range(y.shape[0]):
        z = mlp(p["encoder"], y[j, 0])
        row = [z]
        for k in range(horizon):
            z = (p["A"] + p["B"][0] * u[j, k, 0]) @ z
            row.append(z)
        zs.append(np.stack(row))
    z = np.stack(zs)
    return z, mlp(p["decoder"], z)


@pytest.mark.parametrize("gamma_tc", [0.0, 0.7])
def test_total_loss_is_the_weighted_sum(gamma_tc):
    k_m, k_tm = 4, 3
    params, batch = _batch_and_params(0)
    weights = LossWeights(k_m=k_m, k_tm=k_tm, gamma_id=1.3, gamma_fwd=0.6, gamma_tc=gamma_tc)
    loss, terms = total_loss(SPEC, params, batch, weights)
    z, y_hat = _np_forward_model(params, batch, weights.horizon)
    y, mask = np.asarray(batch.y), np.asarray(batch.mask)
    l_id, l_fwd, l_tc = ref_identity(y_hat, y), ref_forward(y_hat, y, mask, k_m), ref_consistency(z, mask, k_tm)
    assert l_tc > 1e-4  # the consistency term is not trivially zero here
    np.testing.assert_allclose(float(terms["loss/id"]), l_id, rtol=1e-5)
    np.testing.assert_allclose(float(terms["loss/fwd"]), l_fwd, rtol=1e-5)
    np.testing.assert_allclose(float(terms["loss/tc"]), l_tc, rtol=1e-4)
    np.testing.assert_allclose(float(loss), 1.3 * l_id + 0.6 * l_fwd + gamma_tc * l_tc, rtol=1e-5)


def test_tc_off_drops_the_consistency_term():
    params, batch = _batch_and_params(1)
    weights = LossWeights(k_m=4, k_tm=3, gamma_id=1.0, gamma_fwd=2.0, gamma_tc=5.0)
    on, terms = total_loss(SPEC, params, batch, weights, True)
    off, terms_off = total_loss(SPEC, params, batch, weights, False)
    blran, _ = total_loss(SPEC, params, batch, LossWeights(k_m=4, k_tm=3, gamma_id=1.0, gamma_fwd=2.0, gamma_tc=0.0))
    np.testing.assert_allclose(float(off), float(terms["loss/id"]) + 2.0 * float(terms["loss/fwd"]), rtol=1e-6)
    np.testing.assert_allclose(float(off), float(blran), rtol=1e-6)
    np.testing.assert_allclose(float(on) - float(off), 5.0 * float(terms["loss/tc"]), rtol=1e-5)
    assert float(on) > float(off)
    # tc_on is traced here (as the epoch gate inside the jitted train step is); terms do not depend on it
    np.testing.assert_allclose(float(terms_off["loss/tc"]), float(terms["loss/tc"]), rtol=1e-6)


def test_loss_weights_horizon():
    assert LossWeights(k_m=12, k_tm=2).horizon == 12
    assert LossWeights(k_m=3, k_tm=5).horizon == 5
    assert losses_lib.LossWeights().gamma_tc == 2.0
