"""Evaluation: the paper's time-averaged relative error, and the summary over seeds and ICs."""

from __future__ import annotations

import json
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from tcblran_jax import data as data_lib
from tcblran_jax import evaluate as eval_lib
from tcblran_jax import model as model_lib
from tcblran_jax.evaluate import summarize, trajectory_errors

K = 250


def _truth(seed=0, n_ics=4):
    """Lifted test trajectories `y (N, K, 64)` of 2-D states bounded away from zero, and the basis Q."""
    rng = np.random.default_rng(seed)
    q = data_lib.lift_matrix(jax.random.key(seed), 64, 2)
    t = 0.1 * np.arange(K)
    phase = rng.uniform(0, 2 * np.pi, size=(n_ics, 1))
    x = np.stack([np.cos(t + phase) + 1.5, 0.7 * np.sin(t + phase)], axis=-1)  # (N, K, 2)
    return x, x @ q.T, q


def _ref_error(x_hat, x):
    """(1/K) sum_k ||xhat_k - x_k|| / ||x_k||, as a loop."""
    total = 0.0
    for k in range(x.shape[0]):
        total += np.linalg.norm(x_hat[k] - x[k]) / np.linalg.norm(x[k])
    return total / x.shape[0]


def test_perfect_prediction_scores_zero():
    _, y, q = _truth()
    err, vs_time = trajectory_errors(y.copy(), y, q)
    assert err.shape == (4,) and vs_time.shape == (4, K)
    np.testing.assert_array_equal(err, 0.0)
    np.testing.assert_array_equal(vs_time, 0.0)


def test_twice_the_truth_scores_exactly_one():
    _, y, q = _truth()
    err, vs_time = trajectory_errors(2.0 * y, y, q)
    np.testing.assert_array_equal(err, 1.0)
    np.testing.assert_array_equal(vs_time, 1.0)


def test_k0_term_is_part_of_the_mean():
    x, y, q = _truth(1)
    y_hat = y.copy()
    eps = 0.3
    y_hat[:, 0] = (1.0 + eps) * y[:, 0]  # wrong only at k = 0, by eps relative
    err, vs_time = trajectory_errors(y_hat, y, q)
    np.testing.assert_allclose(err, eps / K, rtol=1e-12)
    np.testing.assert_allclose(vs_time[:, 0], eps, rtol=1e-12)
    np.testing.assert_array_equal(vs_time[:, 1:], 0.0)


def test_error_matches_a_loop_in_the_original_coordinates():
    x, y, q = _truth(2)
    rng = np.random.default_rng(3)
    y_hat = y + 0.05 * rng.normal(size=y.shape)
    err, vs_time = trajectory_errors(y_hat, y, q)
    for i in range(x.shape[0]):
        np.testing.assert_allclose(err[i], _ref_error(y_hat[i] @ q, x[i]), rtol=1e-12)
    # the error is measured after rotating back: a prediction error orthogonal to the lift's range is invisible
    perp = rng.normal(size=y.shape)
    perp -= perp @ q @ q.T
    err_perp, _ = trajectory_errors(y + perp, y, q)
    np.testing.assert_allclose(err_perp, 0.0, atol=1e-12)
    # and an error inside its range counts fully (norms are preserved by Q)
    shift = np.array([0.1, -0.2]) @ q.T
    err_in, _ = trajectory_errors(y + shift, y, q)
    for i in range(x.shape[0]):
        np.testing.assert_allclose(err_in[i], _ref_error(x[i] + np.array([0.1, -0.2]), x[i]), rtol=1e-10)


def _blown_up_predictions():
    _, y, q = _truth()
    y_hat = y.copy()
    y_hat[1, 100:] = np.nan  # a rollout gone NaN
    y_hat[2, 5] = np.inf  # and one that overflowed
    y_hat[2, 6] = 1e300  # finite, but its error overflows
    return y_hat, y, q


def test_non_finite_predictions_are_infinite_errors():
    y_hat, y, q = _blown_up_predictions()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the values are under test here, not the warnings
        err, vs_time = trajectory_errors(y_hat, y, q)
    assert np.isinf(vs_time[1, 100:]).all() and np.isinf(vs_time[2, 5])
    assert np.isfinite(vs_time[1, :100]).all() and np.isfinite(vs_time[2, 7:]).all()
    assert np.isinf(err[1]) and np.isinf(err[2])
    assert err[0] == 0.0 and err[3] == 0.0


def test_non_finite_predictions_evaluate_without_runtime_warnings():
    """Blown-up rollouts are an expected outcome (they are reported as counts), so scoring them must
    not emit numpy RuntimeWarnings (the project runs its tests with warnings as errors)."""
    y_hat, y, q = _blown_up_predictions()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        err, vs_time = trajectory_errors(y_hat, y, q)
    assert np.isinf(err[1]) and np.isinf(err[2])


# ------------------------------------------------- summary


def test_summarize_excludes_diverged_seeds():
    rng = np.random.default_rng(0)
    s, n = 3, 5
    errors = rng.uniform(0.1, 0.5, size=(s, n))
    errors[1] = 1e6  # the diverged seed has absurd errors
    vs_time = rng.uniform(0.0, 1.0, size=(s, n, 7))
    vs_time[1] = 1e6
    out = summarize(errors, vs_time, np.array([False, True, False]))
    kept = errors[[0, 2]].ravel()
    summ = out["summary"]
    assert summ["count"] == 10 and summ["nonfinite"] == 0
    np.testing.assert_allclose(summ["mean"], kept.mean(), rtol=1e-12)
    np.testing.assert_allclose(summ["median"], np.median(kept), rtol=1e-12)
    np.testing.assert_allclose(summ["std"], kept.std(), rtol=1e-12)
    np.testing.assert_allclose([summ["min"], summ["max"]], [kept.min(), kept.max()], rtol=1e-12)
    np.testing.assert_allclose([summ["q05"], summ["q95"]], np.quantile(kept, [0.05, 0.95]), rtol=1e-12)
    assert out["num_diverged_seeds"] == 1
    np.testing.assert_allclose(out["seed_means"]["mean"], np.mean([errors[0].mean(), errors[2].mean()]), rtol=1e-12)
    assert out["seed_means"]["count"] == 2
    # per-seed records keep every seed, flagged
    assert [p["diverged"] for p in out["per_seed"]] == [False, True, False]
    np.testing.assert_allclose(out["per_seed"][1]["per_ic"], errors[1])
    np.testing.assert_allclose(out["per_seed"][2]["mean"], errors[2].mean(), rtol=1e-12)
    # the error-vs-time band is over the kept seeds only
    curves = vs_time[[0, 2]].reshape(-1, 7)
    np.testing.assert_allclose(out["error_vs_time"]["median"], np.median(curves, axis=0), rtol=1e-12)
    np.testing.assert_allclose(out["error_vs_time"]["q95"], np.quantile(curves, 0.95, axis=0), rtol=1e-12)
    json.dumps(out, allow_nan=False)


def _summary_inputs():
    rng = np.random.default_rng(1)
    errors = rng.uniform(0.1, 0.5, size=(2, 4))
    errors[0, 2] = np.inf  # one rollout of a kept seed blew up
    errors[1, 0] = np.inf
    vs_time = rng.uniform(0.0, 1.0, size=(2, 4, 6))
    vs_time[0, 2, 3:] = np.inf
    vs_time[1, 0, 1:] = np.inf
    return errors, vs_time


def test_summarize_counts_non_finite_rollouts_instead_of_nan_means():
    errors, vs_time = _summary_inputs()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the values are under test here, not the warnings
        out = summarize(errors, vs_time, np.array([False, False]))
    summ = out["summary"]
    assert summ["count"] == 8 and summ["nonfinite"] == 2
    finite = errors[np.isfinite(errors)]
    assert np.isfinite(summ["mean"])
    np.testing.assert_allclose(summ["mean"], finite.mean(), rtol=1e-12)
    np.testing.assert_allclose(summ["median"], np.median(finite), rtol=1e-12)
    assert out["per_seed"][0]["nonfinite"] == 1 and out["per_seed"][1]["nonfinite"] == 1
    np.testing.assert_allclose(out["per_seed"][0]["mean"], np.delete(errors[0], 2).mean(), rtol=1e-12)
    assert out["per_seed"][0]["per_ic"][2] is None  # JSON-safe: no NaN/Infinity tokens
    # the error-vs-time band at k = 0 has no blow-up: a plain number
    np.testing.assert_allclose(out["error_vs_time"]["median"][0], np.median(vs_time[:, :, 0]), rtol=1e-12)
    json.dumps(out, allow_nan=False)


def test_summarize_non_finite_rollouts_without_runtime_warnings():
    """A blown-up rollout among the kept seeds puts inf into the error-vs-time curves; the quantile
    band over them must not emit RuntimeWarnings (numpy interpolates inf - inf = nan there)."""
    errors, vs_time = _summary_inputs()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = summarize(errors, vs_time, np.array([False, False]))
    assert out["summary"]["nonfinite"] == 2


def test_summarize_all_seeds_diverged_is_json_safe():
    errors = np.full((2, 3), np.inf)
    out = summarize(errors, np.full((2, 3, 4), np.inf), np.array([True, True]))
    assert out["summary"]["count"] == 0 and out["summary"]["mean"] is None
    assert out["num_diverged_seeds"] == 2
    json.dumps(out, allow_nan=False)


# ------------------------------------------------- predictions are unscaled before the metric


def test_predict_unscales_exactly():
    spec = model_lib.ModelSpec(obs_dim=4, input_dim=1, latent_dim=3, hidden=5, depth=1)
    rng = np.random.default_rng(0)
    params = {
        "encoder": {"dense0": {"kernel": rng.normal(size=(4, 5)), "bias": rng.normal(size=5)},
                    "dense1": {"kernel": rng.normal(size=(5, 3)), "bias": rng.normal(size=3)}},
        "decoder": {"dense0": {"kernel": rng.normal(size=(3, 5)), "bias": rng.normal(size=5)},
                    "dense1": {"kernel": rng.normal(size=(5, 4)), "bias": rng.normal(size=4)}},
        "A": 0.9 * np.eye(3), "B": 0.1 * rng.normal(size=(1, 3, 3)),
    }
    stacked = jax.tree.map(lambda a: jnp.asarray(np.stack([a, 0.5 * a]), jnp.float32), params)
    y_train = rng.normal(size=(20, 4)) * 3 + 7
    scaler = data_lib.Scaler.fit(y_train)
    y0 = rng.normal(size=(3, 4)) * 3 + 7
    u = rng.uniform(-0.15, 0.15, size=(3, 6, 1))
    out = eval_lib.predict(spec, stacked, scaler, y0, u)
    assert out.shape == (2, 3, 7, 4)
    for s in range(2):
        p = jax.tree.map(lambda a: a[s], stacked)
        scaled = np.asarray(model_lib.rollout(spec, p, jnp.asarray(scaler.scale(y0), jnp.float32),
                                              jnp.asarray(u, jnp.float32)), np.float64)
        np.testing.assert_allclose(out[s], scaler.unscale(scaled), rtol=1e-5, atol=1e-5)
        # which is far from the scaled values: the unscale really happened
        assert np.max(np.abs(out[s] - scaled)) > 1.0
