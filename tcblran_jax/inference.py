"""Predict from a finished run's checkpoint on a user's inputs (the `experiments.predict` command)."""

from __future__ import annotations

import io
import logging
import os

import numpy as np

from tcblran_jax import atomic
from tcblran_jax import evaluate as eval_lib
from tcblran_jax import episodes as episodes_lib
from tcblran_jax import folder as folder_lib
from tcblran_jax import loading
from tcblran_jax.data import DataError
from tcblran_jax.files import numeric, read_npz, validate_rollout_inputs

log = logging.getLogger("tcblran_jax")


def load_inputs(path: str, obs_dim: int, input_dim: int, *, dt: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """`y0 (N, n)` and `u (N, K, m)` from an `.npz`, checked against the run's dimensions.

    The input holds `y0` and `u`, or is an episode file (or folder) in a training file's forms: each
    episode is predicted from its first sample under its inputs (episodes of one length only). With
    `dt`, an episode file's sampling step must equal it.
    """
    folder = os.path.isdir(path)
    arrays = {} if folder else read_npz(path, "input")
    if "y0" in arrays and ("y" in arrays or "y_0" in arrays):
        raise DataError("input: give y0 and u, or episodes y and u (or y_0, u_0, ...), not both")
    if folder or "y" in arrays or "y_0" in arrays:
        episodes = (episodes_lib.load_episodes(path, label="input", need_time=False) if folder
                    else episodes_lib.parse_episodes(arrays, need_time=False))
        if dt is not None and episodes.dt is not None and abs(episodes.dt - dt) > 1e-9 * dt:
            raise DataError(f"input: sampling step {episodes.dt:.9g} differs from the run's dt={dt:.9g}")
        y0, u = episodes_lib.rollout_inputs(episodes)
        validate_rollout_inputs(y0, u, obs_dim, input_dim, names=("y", "u"))
        return y0, u
    for k in ("y0", "u"):
        if k not in arrays:
            raise DataError(f"input: missing array {k!r}; need y0 (N, n) and u (N, K, m), or episodes y and u")
    y0, u = numeric("y0", arrays["y0"]), numeric("u", arrays["u"])
    validate_rollout_inputs(y0, u, obs_dim, input_dim)
    return y0, u


def ensemble_members(y: np.ndarray, diverged: set[int]) -> tuple[list[int], list[str]]:
    """The seeds the mean and median are taken over (those that did not diverge), and warnings."""
    kept = list(eval_lib.kept_seeds([s in diverged for s in range(y.shape[0])]))
    warnings = []
    if len(diverged) == y.shape[0]:
        warnings.append(f"every seed diverged in training: y_mean and y_median average all {len(kept)} of them")
    elif diverged:
        warnings.append(f"seeds {sorted(diverged)} diverged in training and are left out of y_mean and y_median")
    bad = int(np.size(y) - np.count_nonzero(np.isfinite(y)))
    if bad:
        warnings.append(f"{bad} predicted values are not finite (a seed's rollout blew up)")
    return kept, warnings


def run(args: dict) -> dict:
    """Predict from `args["run_dir"]` on `args["input"]` into `args["output"]`, which may lie in no run
    folder and is replaced only with `args["overwrite"]`; the arrays written."""
    folder_lib.check_output(args["output"], (args["input"], os.path.join(args["run_dir"], loading.RESULTS)))
    folder_lib.check_new(args["output"], args.get("overwrite", False))
    model = loading.load_run(args["run_dir"])
    y0, u = load_inputs(args["input"], model.obs_dim, model.input_dim, dt=model.dt)
    y = eval_lib.predict(model.spec, model.params, model.scaler, y0, u, reencode_every=model.reencode_every)
    kept, warnings = ensemble_members(y, {s for s, diverged in enumerate(model.diverged) if diverged})
    for line in warnings:
        log.warning("%s", line)
    with np.errstate(invalid="ignore", over="ignore"):
        out = {"y": y, "y_mean": y[kept].mean(axis=0), "y_median": np.median(y[kept], axis=0),
               "seeds_in_mean": np.asarray(kept), "warnings": np.asarray(warnings, dtype=str)}
    buffer = io.BytesIO()
    np.savez(buffer, **out)
    atomic.write_bytes_atomic(args["output"], buffer.getvalue())
    return out
