"""User trajectory files (`.npz`): reading, validation with one-line errors naming the array, and
the dataset they give."""

from __future__ import annotations

import hashlib
import os

import jax
import numpy as np

from tcblran_jax.data import DataError, Dataset, Scaler, add_noise



_REQUIRED = ("y", "u", "dt")
_OPTIONAL = ("test_y0", "test_u", "test_y")


def numeric(name: str, a) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype.kind not in "iuf":
        raise DataError(f"{name}: dtype {a.dtype} is not numeric")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
        raise DataError(f"{name}: contains {bad} NaN or Inf value(s)")
    return a


def _rank(name: str, a: np.ndarray, rank: int, form: str) -> None:
    if a.ndim != rank:
        raise DataError(f"{name}: expected rank {rank} {form}, got shape {a.shape}")


def validate_rollout_inputs(y0, u, obs_dim: int, input_dim: int, names=("y0", "u")) -> None:
    """Initial observations `(N, obs_dim)` and input sequences `(N, K, input_dim)` that belong together."""
    _rank(names[0], y0, 2, "(N, n)")
    _rank(names[1], u, 3, "(N, K, m)")
    if y0.shape[1] != obs_dim:
        raise DataError(f"{names[0]}: {y0.shape[1]} channels, expected {obs_dim}")
    if u.shape[0] != y0.shape[0] or u.shape[2] != input_dim:
        raise DataError(f"{names[1]}: shape {u.shape} does not match (N={y0.shape[0]}, K, m={input_dim})")


def validate_trajectory(arrays: dict, *, min_samples: int = 2) -> dict:
    """Check and convert the arrays of a trajectory file; raises `DataError` naming the array."""
    missing = [k for k in _REQUIRED if k not in arrays]
    if missing:
        raise DataError(f"missing array(s) {missing}; a trajectory file needs y (T, n), u (T-1, m), dt")
    unknown = sorted(set(arrays) - set(_REQUIRED) - set(_OPTIONAL))
    if unknown:
        raise DataError(f"unknown array(s) {unknown}; allowed: {list(_REQUIRED + _OPTIONAL)}")
    out = {k: numeric(k, arrays[k]) for k in arrays}
    y, u, dt = out["y"], out["u"], out["dt"]
    _rank("y", y, 2, "(T, n)")
    _rank("u", u, 2, "(T-1, m)")
    if y.shape[1] < 1 or u.shape[1] < 1:
        raise DataError(f"y and u need at least one channel, got y {y.shape}, u {u.shape}")
    if dt.size != 1:
        raise DataError(f"dt: expected a scalar, got shape {dt.shape}")
    out["dt"] = float(dt.reshape(()))
    if out["dt"] <= 0:
        raise DataError(f"dt: must be positive, got {out['dt']}")
    if u.shape[0] != y.shape[0] - 1:
        raise DataError(f"u: length {u.shape[0]} must be len(y) - 1 = {y.shape[0] - 1}")
    if y.shape[0] < min_samples:
        raise DataError(f"y: {y.shape[0]} samples, the training window needs at least {min_samples}")
    present = [k for k in _OPTIONAL if k in out]
    if present and len(present) != len(_OPTIONAL):
        raise DataError(f"test arrays come together: got {present}, need all of {list(_OPTIONAL)}")
    if present:
        y0, tu, ty = out["test_y0"], out["test_u"], out["test_y"]
        n = y.shape[1]
        validate_rollout_inputs(y0, tu, n, u.shape[1], names=("test_y0", "test_u"))
        _rank("test_y", ty, 3, "(N, K+1, n)")
        if ty.shape != (y0.shape[0], tu.shape[1] + 1, n):
            raise DataError(f"test_y: shape {ty.shape}, expected {(y0.shape[0], tu.shape[1] + 1, n)}")
        if not np.allclose(ty[:, 0], y0):
            raise DataError("test_y: its first sample must equal test_y0")
    return out


def load_trajectory_file(path: str, *, min_samples: int = 2) -> dict:
    """Load and validate a `.npz` trajectory file (see `validate_trajectory`)."""
    if not path:
        raise DataError("data.path is empty: system=from_file needs data.path=FILE.npz")
    return validate_trajectory(read_npz(path, "data.path"), min_samples=min_samples)


def read_npz(path: str, label: str) -> dict:
    """Every array of an `.npz` file; a missing or unreadable file is a `DataError` naming `label`.

    The file is closed even when it is corrupt.
    """
    if not os.path.isfile(path):
        raise DataError(f"{label}={path!r}: no such file")
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except Exception as err:  # a corrupt or non-npz file
        raise DataError(f"{label}={path!r}: not a readable .npz file ({err})") from None


def file_dataset(
    path: str,
    *,
    key: jax.Array,
    n_train: int | None,
    snr_db: float | None,
    per_channel_scaling: bool = False,
    min_samples: int = 2,
) -> Dataset:
    """A dataset from a user's trajectory file; observations are the states (identity basis)."""
    arrays = load_trajectory_file(path, min_samples=min_samples)
    y, u = arrays["y"], arrays["u"]
    n_train = y.shape[0] if n_train is None else n_train
    if not 2 <= n_train <= y.shape[0]:
        raise DataError(f"y: {y.shape[0]} samples, fewer than the training window n_train={n_train}")
    y_noisy = add_noise(key, y, snr_db)
    y_train, u_train = y_noisy[:n_train], u[: n_train - 1]
    has_test = "test_y" in arrays
    return Dataset(
        y_train=y_train,
        u_train=u_train,
        scaler=Scaler.fit(y_train, per_channel_scaling),
        state_basis=np.eye(y.shape[1]),
        dt=arrays["dt"],
        eval_y=arrays["test_y"] if has_test else None,
        eval_u=arrays["test_u"] if has_test else None,
        info={"system": "from_file", "path": os.path.abspath(path), "snr_db": snr_db, "split": "test"},
    )


def file_digest(path: str) -> str:
    """The SHA-256 of a file's bytes (what a from_file run's fingerprint covers); missing is a `DataError`."""
    if not path or not os.path.isfile(path):
        raise DataError(f"data.path={path!r}: no such file")
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
