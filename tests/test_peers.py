"""Tests for the classical baseline peers (DMDc, EDMDc, bilinear EDMD, persistence)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tcblran_jax.peers import (
    PEERS,
    BilinearEDMDModel,
    DMDcModel,
    EDMDcModel,
    PersistenceModel,
    dmdc_operators,
    fit_bilinear_edmd,
    fit_dmdc,
    fit_edmdc,
    fit_persistence,
    monomial_dictionary,
    n_dictionary_terms,
    predict,
)
from tcblran_jax.peers.cv import cross_validation_folds
from tcblran_jax.peers.fit import DEGREE_GRID, RANK_GRID, RIDGE_GRID


def _rel_err(pred, true):
    return float(np.linalg.norm(pred - true) / np.linalg.norm(true))


def _stable_matrix(rng, d, radius):
    a = rng.normal(size=(d, d))
    return a * (radius / np.max(np.abs(np.linalg.eigvals(a))))


def _rollout(step, x0_NxD, u_NxKxM):
    xs = [x0_NxD]
    for k in range(u_NxKxM.shape[1]):
        xs.append(step(xs[-1], u_NxKxM[:, k]))
    return np.stack(xs, axis=1)


def _trajectory(step, x0_D, u_TxM):
    return _rollout(step, x0_D[None], u_TxM[None])[0]


def _lifted_noisy_data(rng, T=256, n=64, m=1):
    """Noisy (20 dB) 64-D lift of a 2-D controlled nonlinear system."""
    x = np.zeros((T, 2))
    x[0] = [0.5, -0.3]
    u = rng.uniform(-1, 1, (T - 1, m))
    for k in range(T - 1):
        x1, x2 = x[k]
        x[k + 1] = [0.95 * x1 + 0.1 * x2, 0.9 * x2 - 0.1 * x1**2 + 0.1 * u[k].sum() * (1 + x1)]
    y = np.tanh(x @ rng.normal(size=(2, n)) + 0.1 * rng.normal(size=n))
    y = y + rng.normal(size=y.shape) * 0.1 * np.sqrt(np.mean(y**2))
    return y, u


# ----------------------------------------------------------------------------- recovery


def test_dmdc_recovers_linear_system():
    rng = np.random.default_rng(0)
    n, m, T = 6, 2, 101
    a, b = _stable_matrix(rng, n, 0.9), rng.normal(size=(n, m))
    step = lambda x, u: x @ a.T + u @ b.T  # noqa: E731
    u = rng.normal(size=(T - 1, m))
    y = _trajectory(step, rng.normal(size=n), u)

    model = fit_dmdc(y, u, rank=n, ridge=0.0)
    assert isinstance(model, DMDcModel) and model.rank == n and model.ridge == 0.0
    assert math.isnan(model.cv_mse)
    a_hat, b_hat = dmdc_operators(model)
    np.testing.assert_allclose(a_hat, a, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(b_hat, b, rtol=1e-6, atol=1e-8)

    y0, u_test = rng.normal(size=(5, n)), rng.normal(size=(5, 30, m))
    pred = predict(model, y0, u_test)
    assert pred.shape == (5, 31, n)
    assert _rel_err(pred, _rollout(step, y0, u_test)) < 1e-6


def test_dmdc_truncated_rank_is_not_exact():
    """Sanity check that the recovery test can fail: rank 3 < n loses information."""
    rng = np.random.default_rng(0)
    n, m, T = 6, 1, 101
    a, b = _stable_matrix(rng, n, 0.9), rng.normal(size=(n, m))
    step = lambda x, u: x @ a.T + u @ b.T  # noqa: E731
    u = rng.normal(size=(T - 1, m))
    y = _trajectory(step, rng.normal(size=n), u)
    y0, u_test = rng.normal(size=(5, n)), rng.normal(size=(5, 30, m))
    pred = predict(fit_dmdc(y, u, rank=3), y0, u_test)
    assert _rel_err(pred, _rollout(step, y0, u_test)) > 1e-2


@pytest.mark.parametrize("m", [1, 2])
def test_bilinear_edmd_recovers_bilinear_system(m):
    rng = np.random.default_rng(1)
    d, n, T = 3, 5, 101
    a = _stable_matrix(rng, d, 0.97)
    bs = [0.3 * rng.normal(size=(d, d)) for _ in range(m)]
    c = rng.normal(size=(n, d))  # observations y = c z

    def step(z, u):
        return z @ a.T + sum(u[:, i : i + 1] * (z @ bs[i].T) for i in range(m))

    u = rng.uniform(-1, 1, (T - 1, m))
    y = _trajectory(step, rng.normal(size=d), u) @ c.T
    z0, u_test = rng.normal(size=(4, d)), rng.uniform(-1, 1, (4, 20, m))
    true = _rollout(step, z0, u_test) @ c.T

    for relift in (False, True):
        model = fit_bilinear_edmd(y, u, rank=d, degree=1, ridge=0.0, relift=relift)
        assert isinstance(model, BilinearEDMDModel)
        assert model.A.shape == (d + 1, d + 1) and model.B.shape == (m, d + 1, d + 1)
        assert _rel_err(predict(model, z0 @ c.T, u_test), true) < 1e-6

    # A model linear in u cannot represent the bilinear term.
    linear = fit_edmdc(y, u, rank=d, degree=1, ridge=0.0)
    assert _rel_err(predict(linear, z0 @ c.T, u_test), true) > 1e-3


def test_edmdc_degree_one_recovers_linear_system():
    rng = np.random.default_rng(2)
    d, n, m, T = 3, 5, 2, 101
    a, b = _stable_matrix(rng, d, 0.9), rng.normal(size=(d, m))
    c = rng.normal(size=(n, d))
    step = lambda x, u: x @ a.T + u @ b.T  # noqa: E731
    u = rng.normal(size=(T - 1, m))
    y = _trajectory(step, rng.normal(size=d), u) @ c.T
    x0, u_test = rng.normal(size=(4, d)), rng.normal(size=(4, 25, m))
    true = _rollout(step, x0, u_test) @ c.T
    for relift in (False, True):
        model = fit_edmdc(y, u, rank=d, degree=1, ridge=0.0, relift=relift)
        assert isinstance(model, EDMDcModel) and model.B.shape == (d + 1, m)
        assert (model.rank, model.degree, model.ridge, model.relift) == (d, 1, 0.0, relift)
        assert _rel_err(predict(model, x0 @ c.T, u_test), true) < 1e-6


def _polynomial_data(rng, T=100, n_test=4, K=20):
    step = lambda x, u: 0.9 * x + 0.1 * x**2 + u  # noqa: E731
    c = rng.normal(size=(3, 1))
    c /= np.linalg.norm(c)
    u = rng.uniform(-0.1, 0.1, (T - 1, 1))
    x = _trajectory(step, np.array([0.3]), u)
    assert np.max(np.abs(x)) < 0.9  # stays in the basin of the stable fixed point 0
    x0, u_test = rng.uniform(-0.3, 0.3, (n_test, 1)), rng.uniform(-0.1, 0.1, (n_test, K, 1))
    return x @ c.T, u, x0 @ c.T, u_test, _rollout(step, x0, u_test) @ c.T


@pytest.mark.parametrize("fit", [fit_edmdc, fit_bilinear_edmd])
def test_relift_reproduces_polynomial_system(fit):
    rng = np.random.default_rng(3)
    y, u, y0, u_test, true = _polynomial_data(rng)
    model = fit(y, u, rank=1, degree=2, ridge=0.0, relift=True)
    pred = predict(model, y0, u_test)
    assert pred.shape == true.shape
    assert _rel_err(pred, true) < 1e-6
    # Without re-lifting, x^2 is propagated linearly, which is not closed.
    plain = fit(y, u, rank=1, degree=2, ridge=0.0, relift=False)
    assert _rel_err(predict(plain, y0, u_test), true) > 1e-5


def test_monomial_dictionary_terms():
    z = np.array([[2.0, 3.0]])
    psi = monomial_dictionary(z, 3)
    assert psi.shape == (1, n_dictionary_terms(2, 3)) == (1, 10)
    np.testing.assert_allclose(psi[0, :3], [1.0, 2.0, 3.0])
    expected = sorted([4.0, 6.0, 9.0, 8.0, 12.0, 18.0, 27.0])
    np.testing.assert_allclose(sorted(psi[0, 3:]), expected)


# ----------------------------------------------------------------------------- persistence / shapes


def test_persistence_returns_y0():
    rng = np.random.default_rng(4)
    y, u = rng.normal(size=(20, 7)), rng.normal(size=(19, 2))
    model = fit_persistence(y, u)
    assert isinstance(model, PersistenceModel)
    y0 = rng.normal(size=(3, 7))
    pred = predict(model, y0, rng.normal(size=(3, 9, 2)))
    assert pred.shape == (3, 10, 7)
    np.testing.assert_array_equal(pred, np.repeat(y0[:, None], 10, axis=1))


@pytest.mark.parametrize("m", [1, 2])
def test_all_peers_shapes(m):
    rng = np.random.default_rng(5)
    y, u = _lifted_noisy_data(rng, T=64, n=16, m=m)
    y0, u_test = y[:3], rng.uniform(-1, 1, (3, 7, m))
    for name, fit in PEERS.items():
        model = fit(y, u)
        pred = predict(model, y0, u_test)
        assert pred.shape == (3, 8, 16), name
        assert np.all(np.isfinite(pred)), name
        assert predict(model, y0, u_test[:, :0]).shape == (3, 1, 16), name


# ----------------------------------------------------------------------------- cross-validation


def test_cv_picks_grid_values_and_records_them():
    rng = np.random.default_rng(6)
    y, u = _lifted_noisy_data(rng)
    models = {name: fit(y, u) for name, fit in PEERS.items()}
    assert models["dmdc"].rank in RANK_GRID and models["dmdc"].ridge == 0.0
    for name in ("edmdc", "bilinear_edmd", "edmdc_relift", "bilinear_edmd_relift"):
        model = models[name]
        assert model.rank in RANK_GRID, name
        assert model.degree in DEGREE_GRID, name
        assert model.ridge in RIDGE_GRID, name
        assert model.relift == name.endswith("relift"), name
        assert math.isfinite(model.cv_mse) and model.cv_mse > 0, name
    dmdc_cv = fit_dmdc(y, u, ridge=None)
    assert dmdc_cv.ridge in RIDGE_GRID and math.isfinite(dmdc_cv.cv_mse)


def test_cv_explicit_values_are_kept():
    rng = np.random.default_rng(7)
    y, u = _lifted_noisy_data(rng, T=64, n=16)
    model = fit_edmdc(y, u, rank=3, degree=2, ridge=1e-3)
    assert (model.rank, model.degree, model.ridge) == (3, 2, 1e-3)
    assert math.isnan(model.cv_mse)
    partial = fit_bilinear_edmd(y, u, rank=5)
    assert partial.rank == 5 and partial.degree in DEGREE_GRID and partial.ridge in RIDGE_GRID
    assert math.isfinite(partial.cv_mse)


def test_cv_does_not_underfit_rank():
    """Noise-free rank-3 linear system in 20-D: CV must reject rank 2 and reach ~0 error."""
    rng = np.random.default_rng(8)
    d, n, T = 3, 20, 120
    a, b = _stable_matrix(rng, d, 0.95), rng.normal(size=(d, 1))
    c = rng.normal(size=(n, d))
    u = rng.normal(size=(T - 1, 1))
    y = _trajectory(lambda x, v: x @ a.T + v @ b.T, rng.normal(size=d), u) @ c.T
    model = fit_dmdc(y, u)
    assert model.rank >= d
    assert model.cv_mse < 1e-12 * np.mean(y**2)


def test_cv_folds_do_not_cross_held_out_block():
    T = 50
    folds = cross_validation_folds(T)
    assert len(folds) == 4
    held = set()
    for fold in folds:
        block = set(range(T)) - set(fold.train_samples.tolist())
        held |= block
        lo, hi = min(block), max(block)
        assert block == set(range(lo, hi + 1))  # contiguous
        for k in fold.transitions:
            assert k not in block and k + 1 not in block
        # every transition touching the block is dropped, and only those
        assert len(fold.transitions) == T - 1 - len(block) - (lo > 0) + (hi == T - 1)
        assert fold.starts.min() >= lo and fold.starts.max() + fold.horizon <= hi
    assert held == set(range(T))
    with pytest.raises(ValueError, match="y"):
        cross_validation_folds(5)


# ----------------------------------------------------------------------------- errors


def test_bad_inputs_raise_naming_the_array():
    rng = np.random.default_rng(9)
    y, u = rng.normal(size=(30, 4)), rng.normal(size=(29, 1))
    bad_y = y.copy()
    bad_y[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"^y contains non-finite"):
        fit_dmdc(bad_y, u, rank=2)
    bad_u = u.copy()
    bad_u[0, 0] = np.inf
    with pytest.raises(ValueError, match=r"^u contains non-finite"):
        fit_edmdc(y, bad_u, rank=2, degree=1, ridge=0.0)
    with pytest.raises(ValueError, match=r"len\(u\)"):
        fit_bilinear_edmd(y, u[:-1], rank=2, degree=1, ridge=0.0)
    with pytest.raises(ValueError, match=r"^u must have shape"):
        fit_persistence(y, u[:, 0])
    with pytest.raises(ValueError, match=r"^y must have shape"):
        fit_dmdc(y[:, 0], u)
    with pytest.raises(ValueError, match="rank"):
        fit_dmdc(y, u, rank=5)
    with pytest.raises(ValueError, match="rank"):
        fit_edmdc(y, u, rank=0, degree=1, ridge=0.0)
    with pytest.raises(ValueError, match="degree"):
        fit_edmdc(y, u, rank=2, degree=0, ridge=0.0)
    with pytest.raises(ValueError, match="ridge"):
        fit_bilinear_edmd(y, u, rank=2, degree=1, ridge=-1.0)

    model = fit_dmdc(y, u, rank=2)
    with pytest.raises(ValueError, match=r"^y0 must have shape"):
        predict(model, rng.normal(size=(3, 5)), rng.normal(size=(3, 4, 1)))
    with pytest.raises(ValueError, match=r"^u must have shape"):
        predict(model, rng.normal(size=(3, 4)), rng.normal(size=(3, 4, 2)))
    with pytest.raises(ValueError, match=r"^u must have shape"):
        predict(model, rng.normal(size=(3, 4)), rng.normal(size=(2, 4, 1)))
    with pytest.raises(ValueError, match=r"^y0 contains non-finite"):
        predict(model, np.full((3, 4), np.nan), rng.normal(size=(3, 4, 1)))
    with pytest.raises(TypeError, match="model"):
        predict("dmdc", y[:3], rng.normal(size=(3, 4, 1)))


def test_extra_trajectories_are_fitted_without_the_junction():
    """Two pieces of a linear system's data: with `extra` the fit is exact; gluing the pieces into
    one sequence (a false transition at the junction) is not."""
    rng = np.random.default_rng(3)
    n, m = 4, 1
    a, b = _stable_matrix(rng, n, 0.9), rng.normal(size=(n, m))
    step = lambda x, u: x @ a.T + u @ b.T  # noqa: E731
    pieces = []
    for _ in range(2):
        u = rng.normal(size=(12, m))
        pieces.append((_trajectory(step, rng.normal(size=n), u), u))
    (y1, u1), (y2, u2) = pieces
    model = fit_dmdc(y1, u1, rank=n, ridge=0.0, extra=[(y2, u2)])
    a_hat, b_hat = dmdc_operators(model)
    np.testing.assert_allclose(a_hat, a, atol=1e-8)
    np.testing.assert_allclose(b_hat, b, atol=1e-8)
    glued = fit_dmdc(np.concatenate([y1, y2]), np.concatenate([u1, rng.normal(size=(1, m)), u2]), rank=n, ridge=0.0)
    assert np.max(np.abs(dmdc_operators(glued)[0] - a)) > 1e-3
    for name in ("edmdc", "bilinear_edmd"):
        fitted = PEERS[name](y1, u1, rank=n, degree=1, ridge=0.0, extra=[(y2, u2)])
        y0, u_test = rng.normal(size=(3, n)), rng.normal(size=(3, 10, m))
        assert _rel_err(predict(fitted, y0, u_test), _rollout(step, y0, u_test)) < 1e-6
    with pytest.raises(ValueError, match="channels"):
        fit_dmdc(y1, u1, rank=n, extra=[(y2[:, :2], u2)])
