"""User trajectory files (`.npz`): reading, array validation with one-line errors naming the array,
sampling steps, and digests. `episodes` parses a file's episodes and builds their dataset.

A file holds one trajectory `y (T, n)`, `u (T-1, m)`; or E episodes stacked, `y (E, T, n)`,
`u (E, T-1, m)`; or numbered episodes of any lengths, `y_0, u_0, y_1, u_1, ...`. The sampling step
is `dt`, or a uniform time vector (`t (T,)`, `t (E, T)` or `t_i`). `data.path` may also be a folder
of such files, their episodes taken in sorted file-name order.
"""

from __future__ import annotations

import hashlib
import os
import re
import zipfile

import numpy as np

from tcblran_jax.data import DataError

REQUIRED = ("y", "u", "dt")
OPTIONAL = ("test_y0", "test_u", "test_y")
INDEXED = re.compile(r"([yut])_(0|[1-9][0-9]*)")
_UNIFORM_RTOL = 1e-9  # a time vector's steps, and the episodes' dt, must agree to this
FORMS = "y (T, n), u (T-1, m); y (E, T, n), u (E, T-1, m); or numbered y_0, u_0, y_1, u_1, ..."


def as_float(name: str, a) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype.kind not in "iuf":
        raise DataError(f"{name}: dtype {a.dtype} is not numeric")
    return a.astype(np.float64)


def _count_bad(a: np.ndarray) -> int:
    return int(np.size(a) - np.count_nonzero(np.isfinite(a)))


def numeric(name: str, a) -> np.ndarray:
    a = as_float(name, a)
    bad = _count_bad(a)
    if bad:
        raise DataError(f"{name}: contains {bad} NaN or Inf value(s)")
    return a


def finite_episodes(name: str, a: np.ndarray) -> None:
    """Every episode `a[i]` of a stacked array is finite; else the first bad one is named."""
    for i in range(a.shape[0]):
        bad = _count_bad(a[i])
        if bad:
            raise DataError(f"{name}: episode {i} contains {bad} NaN or Inf value(s)")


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


def check_pair(y, u, ny: str, nu: str, min_samples: int) -> None:
    """One episode: `y (T, n)` beside `u (T-1, m)` with at least `min_samples` samples."""
    _rank(ny, y, 2, "(T, n)")
    _rank(nu, u, 2, "(T-1, m)")
    if y.shape[1] < 1 or u.shape[1] < 1:
        raise DataError(f"{ny} and {nu} need at least one channel, got {ny} {y.shape}, {nu} {u.shape}")
    if u.shape[0] != y.shape[0] - 1:
        raise DataError(f"{nu}: length {u.shape[0]} must be len({ny}) - 1 = {y.shape[0] - 1}")
    if y.shape[0] < min_samples:
        raise DataError(f"{ny}: {y.shape[0]} samples, the training window needs at least {min_samples}")


def check_test(out: dict, n: int, m: int) -> dict:
    """The optional test arrays, all or none, against `n` channels and `m` inputs."""
    present = [k for k in OPTIONAL if k in out]
    if present and len(present) != len(OPTIONAL):
        raise DataError(f"test arrays come together: got {present}, need all of {list(OPTIONAL)}")
    if not present:
        return {}
    y0, tu, ty = (numeric(k, out[k]) for k in OPTIONAL)
    validate_rollout_inputs(y0, tu, n, m, names=("test_y0", "test_u"))
    _rank("test_y", ty, 3, "(N, K+1, n)")
    if ty.shape != (y0.shape[0], tu.shape[1] + 1, n):
        raise DataError(f"test_y: shape {ty.shape}, expected {(y0.shape[0], tu.shape[1] + 1, n)}")
    if not np.allclose(ty[:, 0], y0):
        raise DataError("test_y: its first sample must equal test_y0")
    return {"test_y0": y0, "test_u": tu, "test_y": ty}


def dt_scalar(dt) -> float:
    dt = numeric("dt", dt)
    if dt.size != 1:
        raise DataError(f"dt: expected a scalar, got shape {dt.shape}")
    value = float(dt.reshape(()))
    if value <= 0:
        raise DataError(f"dt: must be positive, got {value}")
    return value


def time_step(name: str, t, length: int) -> float:
    """The step of a time vector `t (length,)`: increasing and uniform (every step within 1e-9
    relative of the mean step), else a `DataError` naming `name`."""
    t = numeric(name, t)
    if length < 2:
        raise DataError(f"{name}: a time vector needs 2 or more samples, got {length}")
    if t.shape != (length,):
        raise DataError(f"{name}: shape {t.shape}, expected ({length},): one time per sample")
    with np.errstate(over="ignore", invalid="ignore"):
        steps = np.diff(t)
        dt = (t[-1] - t[0]) / (length - 1)
        uneven = np.abs(steps - dt) > _UNIFORM_RTOL * dt
    if not (np.isfinite(dt) and dt > 0):
        raise DataError(f"{name}: times must increase (and stay finite)")
    if np.any(uneven):
        raise DataError(f"{name}: non-uniform sampling (steps from {steps.min():.9g} to {steps.max():.9g}); "
                        f"resample onto a uniform grid")
    return float(dt)


def common_step(steps: list[tuple[str, float]]) -> float | None:
    """The one sampling step of every `(name, dt)`, equal to 1e-9 relative; None if there is none."""
    steps = [(name, dt) for name, dt in steps if dt is not None]
    if not steps:
        return None
    name0, dt0 = steps[0]
    for name, dt in steps[1:]:
        if abs(dt - dt0) > _UNIFORM_RTOL * dt0:
            raise DataError(f"{name}: sampling step {dt:.9g} differs from {name0}'s {dt0:.9g}; "
                            f"every episode needs the same dt")
    return dt0


def check_plain_names(arrays: dict, need_time: bool) -> None:
    missing = [k for k in ("y", "u") if k not in arrays]
    if need_time and "dt" not in arrays and "t" not in arrays:
        missing.append("dt")
    if missing:
        raise DataError(f"missing array(s) {missing}; a trajectory file needs y (T, n), u (T-1, m) and dt "
                        f"(or a time vector t)")
    unknown = sorted(set(arrays) - set(REQUIRED) - {"t"} - set(OPTIONAL))
    if unknown:
        raise DataError(f"unknown array(s) {unknown}; allowed: {list(REQUIRED + ('t',) + OPTIONAL)}, "
                        f"or numbered episodes y_0, u_0, y_1, ...")
    if "dt" in arrays and "t" in arrays:
        raise DataError("dt and t: give the sampling step dt or a time vector t, not both")


def validate_trajectory(arrays: dict, *, min_samples: int = 2, need_time: bool = True) -> dict:
    """Check and convert the arrays of a one-trajectory file (`y (T, n)`, `u (T-1, m)`, `dt` or a
    uniform `t (T,)`, optional test arrays); raises `DataError` naming the array."""
    check_plain_names(arrays, need_time)
    out = {k: numeric(k, arrays[k]) for k in arrays}
    y, u = out["y"], out["u"]
    if y.ndim != 2:
        hint = " (stacked episodes need u (E, T-1, m) beside y (E, T, n))" if y.ndim == 3 else ""
        raise DataError(f"y: expected rank 2 (T, n), got shape {y.shape}{hint}")
    check_pair(y, u, "y", "u", min_samples)
    if "dt" in out:
        out["dt"] = dt_scalar(out["dt"])
    elif "t" in out:
        out["dt"] = time_step("t", out.pop("t"), y.shape[0])
    return {**{k: v for k, v in out.items() if k not in OPTIONAL}, **check_test(out, y.shape[1], u.shape[1])}


def load_trajectory_file(path: str, *, min_samples: int = 2) -> dict:
    """Load and validate a one-trajectory `.npz` file (see `validate_trajectory`)."""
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
        with open(path, "rb") as fh:
            if not zipfile.is_zipfile(fh):  # numpy would call it pickled data, or return a lone .npy array
                raise DataError(f"{label}={path!r}: not a readable .npz file: it is not an .npz (zip) archive")
            fh.seek(0)
            with np.load(fh, allow_pickle=False) as f:
                return {k: f[k] for k in f.files}
    except DataError:
        raise
    except Exception as err:  # an unreadable file or a corrupt archive
        raise DataError(f"{label}={path!r}: not a readable .npz file ({err})") from None


def npz_files(folder: str) -> list[str]:
    """The `.npz` files of a folder, in sorted name order (other files and sub-folders are ignored);
    a `.npz` name that is a symbolic link to nothing (dangling, or a loop) is a `DataError` naming it."""
    names = sorted(f for f in os.listdir(folder) if f.endswith(".npz"))
    for f in names:
        path = os.path.join(folder, f)
        if os.path.islink(path) and not os.path.exists(path):
            raise DataError(f"{path!r}: a symbolic link to nothing (dangling, or a loop); fix or remove it")
    return [f for f in names if os.path.isfile(os.path.join(folder, f))]


def sha256_of(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_digest(path: str) -> str:
    """The SHA-256 of a file's bytes (what a from_file run's fingerprint covers); for a folder, of
    its `.npz` files' names and digests in order. Missing is a `DataError`."""
    if path and os.path.isdir(path):
        h = hashlib.sha256()
        for f in npz_files(path):
            h.update(f"{f}\0{sha256_of(os.path.join(path, f))}\n".encode())
        return h.hexdigest()
    if not path or not os.path.isfile(path):
        raise DataError(f"data.path={path!r}: no such file")
    return sha256_of(path)
