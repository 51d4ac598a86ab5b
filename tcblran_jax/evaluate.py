"""The paper's metric: time-averaged relative error in the original coordinates (docs/method.md §10)."""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np

from tcblran_jax import model as model_lib
from tcblran_jax.data import DataError, Dataset, Scaler


_rollout_seeds = jax.jit(model_lib.rollout_seeds, static_argnames=("spec", "reencode_every"))


def predict(spec: model_lib.ModelSpec, params, scaler: Scaler, y0: np.ndarray, u: np.ndarray,
            *, reencode_every: int | None = None) -> np.ndarray:
    """Raw `y0 (N, n)` under `u (N, K, m)` -> raw predictions `(S, N, K+1, n)` for stacked params."""
    y0_scaled = jnp.asarray(scaler.scale(np.asarray(y0, np.float64)), jnp.float32)
    y_scaled = _rollout_seeds(spec, params, y0_scaled, jnp.asarray(u, jnp.float32), reencode_every=reencode_every)
    return scaler.unscale(np.asarray(y_scaled, np.float64))


def kept_seeds(diverged_S) -> tuple[int, ...]:
    """The seeds an ensemble is taken over: those that did not diverge (all of them if every one did)."""
    diverged = np.asarray(diverged_S, bool).ravel()
    kept = tuple(int(s) for s in np.flatnonzero(~diverged))
    return kept or tuple(range(diverged.size))


def ensemble(y_hat_S: np.ndarray, diverged_S, how: str) -> np.ndarray:
    """One prediction from the seeds that did not diverge: their `mean` or element-wise `median`."""
    members = y_hat_S[list(kept_seeds(diverged_S))]
    if how == "mean":
        return members.mean(axis=0)
    if how == "median":
        return np.median(members, axis=0)
    raise ValueError(f"ensemble must be 'mean' or 'median', got {how!r}")


def relative_error_vs_time(x_hat: np.ndarray, x: np.ndarray) -> np.ndarray:
    """`||x_hat_k - x_k|| / ||x_k||` over the last axis; non-finite predictions give inf."""
    err = np.linalg.norm(x_hat - x, axis=-1) / np.linalg.norm(x, axis=-1)
    return np.where(np.isfinite(err), err, np.inf)


def check_targets(y: np.ndarray, state_basis: np.ndarray, name: str = "test_y") -> None:
    """Refuse evaluation targets whose relative error is undefined: an empty set, a zero state, or
    states whose norm overflows float64 (a `DataError` naming the trajectory and step)."""
    if y.shape[0] == 0:
        raise DataError(f"{name}: the evaluation set is empty")
    with np.errstate(over="ignore"):
        norms = np.linalg.norm(y @ state_basis, axis=-1)
    for bad, what in ((~np.isfinite(norms), "overflows float64"), (norms == 0, "is zero")):
        if bad.any():
            i, k = np.argwhere(bad)[0]
            raise DataError(f"{name}: the state norm of trajectory {i} at step {k} {what}: its relative error is undefined")


def trajectory_errors(y_hat: np.ndarray, y: np.ndarray, state_basis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Errors of predictions `y_hat (..., K, n)` against `y (..., K, n)` after `x = y @ state_basis`.

    Returns the time-averaged error `(...)` and the error vs time `(..., K)`.
    """
    with np.errstate(invalid="ignore", over="ignore"):  # a blown-up rollout scores inf, silently
        vs_time = relative_error_vs_time(y_hat @ state_basis, y @ state_basis)
    return vs_time.mean(axis=-1), vs_time


def stats(values: np.ndarray) -> dict:
    """Mean, median, spread of finite values, with the count of non-finite ones."""
    values = np.asarray(values, np.float64).ravel()
    finite = values[np.isfinite(values)]
    out = {"count": int(values.size), "nonfinite": int(values.size - finite.size)}
    if finite.size == 0:
        return out | {k: None for k in ("mean", "median", "std", "q05", "q25", "q75", "q95", "min", "max")}
    q = np.quantile(finite, [0.05, 0.25, 0.75, 0.95])
    return out | {
        "mean": float(finite.mean()), "median": float(np.median(finite)), "std": float(finite.std()),
        "q05": float(q[0]), "q25": float(q[1]), "q75": float(q[2]), "q95": float(q[3]),
        "min": float(finite.min()), "max": float(finite.max()),
    }


def json_list(a: np.ndarray) -> list:
    return [None if not np.isfinite(v) else float(v) for v in np.asarray(a, np.float64).ravel()]


def summarize(errors_SxN: np.ndarray, vs_time_SxNxK: np.ndarray, diverged_S: np.ndarray) -> dict:
    """The results block: per-IC errors per seed, per-seed mean and median, the summary over the
    seeds that did not diverge in training, and the error vs time (median and 5-95 % band)."""
    diverged_S = np.asarray(diverged_S, bool)
    kept = ~diverged_S
    per_seed = [
        {"seed": s, "diverged": bool(diverged_S[s]), "per_ic": json_list(errors_SxN[s]), **{
            k: v for k, v in stats(errors_SxN[s]).items() if k in ("mean", "median", "nonfinite")}}
        for s in range(errors_SxN.shape[0])
    ]
    curves = vs_time_SxNxK[kept].reshape(-1, vs_time_SxNxK.shape[-1])
    if curves.size:
        with np.errstate(invalid="ignore"):
            band = np.quantile(np.where(np.isfinite(curves), curves, np.inf), [0.05, 0.5, 0.95], axis=0)
        band = np.where(np.isnan(band), np.inf, band)  # quantiles between inf values
    else:
        band = np.full((3, vs_time_SxNxK.shape[-1]), np.nan)
    return {
        "summary": stats(errors_SxN[kept]),
        "seed_means": stats(np.array([s["mean"] if s["mean"] is not None else np.inf for s, k in zip(per_seed, kept) if k])),
        "num_diverged_seeds": int(diverged_S.sum()),
        "per_seed": per_seed,
        "error_vs_time": {"q05": json_list(band[0]), "median": json_list(band[1]), "q95": json_list(band[2])},
    }


def evaluate(spec: model_lib.ModelSpec, params, dataset: Dataset, diverged_S, *,
             reencode_every: int | None = None) -> dict:
    """Score stacked seeds on the dataset's clean evaluation trajectories (open loop from y_0).

    Besides each seed, the seed-mean and seed-median ensembles are scored (`"ensemble"`).
    """
    y_hat = predict(spec, params, dataset.scaler, dataset.eval_y[:, 0], dataset.eval_u, reencode_every=reencode_every)
    errors, vs_time = trajectory_errors(y_hat, dataset.eval_y[None], dataset.state_basis)
    out = summarize(errors, vs_time, diverged_S)
    with np.errstate(all="ignore"):
        out["ensemble"] = {
            how: {"summary": stats(e), "per_ic": json_list(e)}
            for how in ("mean", "median")
            for e in [trajectory_errors(ensemble(y_hat, diverged_S, how), dataset.eval_y, dataset.state_basis)[0]]
        }
    return out


def evaluate_peers(dataset: Dataset, names) -> dict:
    """Fit each classical peer on the (noisy, lifted, raw) training trajectories and score it alike."""
    from tcblran_jax import peers

    out = {}
    for name in names:
        if name not in peers.PEERS:
            raise ValueError(f"unknown peer {name!r}; allowed: {sorted(peers.PEERS)}")
        with np.errstate(all="ignore"):  # a peer may blow up on long rollouts: that is its score
            fitted = peers.PEERS[name](dataset.y_train, dataset.u_train, extra=dataset.extra_train)
            y_hat = peers.predict(fitted, dataset.eval_y[:, 0], dataset.eval_u)
            errors, vs_time = trajectory_errors(y_hat, dataset.eval_y, dataset.state_basis)
        hyper = {k: getattr(fitted, k) for k in ("rank", "degree", "ridge") if hasattr(fitted, k)}
        out[name] = {"summary": stats(errors), "per_ic": json_list(errors), "hyper": hyper,
                     "error_vs_time_median": json_list(np.median(vs_time, axis=0))}
    return out
