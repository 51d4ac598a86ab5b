"""Datasets: the orthogonal lift, SNR noise, min-max scaling, splits, training windows, user files."""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np

from tcblran_jax import systems as systems_lib


class DataError(ValueError):
    """Input data that cannot be used, with the offending array named in the message."""


# ---------------------------------------------------------------- lift, noise, scaling


def lift_matrix(key: jax.Array, lift_dim: int, state_dim: int) -> np.ndarray:
    """`Q (lift_dim, state_dim)` with orthonormal columns: reduced QR of a standard normal matrix."""
    with jax.enable_x64(True):
        g = np.asarray(jax.random.normal(key, (lift_dim, state_dim), dtype=jnp.float64))
    q, _ = np.linalg.qr(g, mode="reduced")
    return q


def noise_variance(y_clean: np.ndarray, snr_db: float) -> float:
    """`mean(y_clean**2) / 10**(snr_db/10)`: one scalar over every entry."""
    return float(np.mean(np.square(y_clean)) / 10.0 ** (snr_db / 10.0))


def gaussian_noise(key: jax.Array, shape, variance: float) -> np.ndarray:
    """I.i.d. float64 Gaussian noise of `variance`."""
    with jax.enable_x64(True):
        e = np.asarray(jax.random.normal(key, shape, dtype=jnp.float64))
    return np.sqrt(variance) * e


def add_noise(key: jax.Array, y_clean: np.ndarray, snr_db: float | None) -> np.ndarray:
    """Additive i.i.d. Gaussian noise at `snr_db` on every channel; `None` means clean."""
    if snr_db is None:
        return np.array(y_clean, dtype=np.float64)
    return y_clean + gaussian_noise(key, y_clean.shape, noise_variance(y_clean, snr_db))


@dataclasses.dataclass(frozen=True)
class Scaler:
    """Min-max map of the training data to [-1, 1]: `scaled = 2 (y - low) / span - 1`."""

    low: np.ndarray  # scalar or (n,)
    span: np.ndarray

    @classmethod
    def fit(cls, y: np.ndarray, per_channel: bool = False) -> "Scaler":
        axis = 0 if per_channel else None
        low, high = np.min(y, axis=axis), np.max(y, axis=axis)
        span = high - low
        if np.any(span <= 0):
            raise DataError("y: constant training data (zero range) cannot be min-max scaled")
        return cls(np.asarray(low, np.float64), np.asarray(span, np.float64))

    def scale(self, y):
        return 2.0 * (y - self.low) / self.span - 1.0

    def unscale(self, y_scaled):
        return (y_scaled + 1.0) * self.span / 2.0 + self.low


# ---------------------------------------------------------------- the dataset


@dataclasses.dataclass(frozen=True)
class Dataset:
    """Everything a run needs: the (noisy, lifted) training window and a clean evaluation set.

    `y_train (N_train, n)` raw observations, `u_train (N_train - 1, m)` (and `extra_train`, more
    trajectories of the same length); `state_basis (n, d)`
    maps observations back to states, `x = y @ state_basis`. Evaluation: `eval_y (N, K+1, n)`
    clean observations under `eval_u (N, K, m)`; `None` when the data brings no test set.
    """

    y_train: np.ndarray
    u_train: np.ndarray
    scaler: Scaler
    state_basis: np.ndarray
    dt: float
    eval_y: np.ndarray | None
    eval_u: np.ndarray | None
    info: dict
    extra_train: tuple = ()  # further training trajectories `((y, u), ...)`, raw like y_train

    @property
    def train_trajectories(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Every training trajectory `(y (T, n), u (T-1, m))`, the paper's first."""
        return [(self.y_train, self.u_train), *self.extra_train]

    @property
    def y_train_scaled(self) -> np.ndarray:
        return self.scaler.scale(self.y_train)

    @property
    def obs_dim(self) -> int:
        return self.y_train.shape[1]

    @property
    def input_dim(self) -> int:
        return self.u_train.shape[1]


def simulated_dataset(
    system: systems_lib.ControlAffineSystem,
    *,
    key: jax.Array,
    dt: float,
    num_samples: int,
    x0,
    u_max: float,
    hold: int,
    n_train: int,
    lift_dim: int,
    snr_db: float | None,
    per_channel_scaling: bool = False,
    num_eval: int = 30,
    eval_steps: int = 250,
    eval_ics: str = "dataset_tail",
    split: str = "test",
    train_trajectories: int = 1,
) -> Dataset:
    """Simulate, lift, add noise, scale on the fit window, and build the evaluation set (SPEC 1, 5).

    `train_trajectories > 1` adds trajectories of `n_train` samples under their own random inputs,
    from initial states drawn uniformly in the box spanned by the first trajectory's training
    states, with noise of the first trajectory's variance (the same sensor); the first trajectory
    and the evaluation sets are unchanged.

    `split="test"` takes the paper's initial conditions (the last `num_eval` states of the
    dataset, or of the fit window with `eval_ics="window_tail"`); `split="validation"` takes
    them from a second trajectory with its own inputs, disjoint from the test set.
    """
    if not 2 <= n_train <= num_samples:
        raise DataError(f"n_train={n_train} must lie in [2, num_samples={num_samples}]")
    k_lift, k_u, k_noise, k_eval, k_val = jax.random.split(key, 5)
    d, m = system.state_dim, system.input_dim
    q = lift_matrix(k_lift, lift_dim, d)
    u = np.asarray(systems_lib.random_control(k_u, num_samples - 1, m, u_max=u_max, hold=hold), np.float64)
    x = systems_lib.simulate(system, np.asarray(x0, np.float64), u, dt)
    y_clean = x @ q.T
    y_noisy = add_noise(k_noise, y_clean, snr_db)
    y_train, u_train = y_noisy[:n_train], u[: n_train - 1]
    variance = 0.0 if snr_db is None else noise_variance(y_clean, snr_db)
    extra = tuple(
        _extra_trajectory(system, k, x[:n_train], q, n_train=n_train, dt=dt, u_max=u_max, hold=hold, variance=variance)
        for k in jax.random.split(jax.random.fold_in(key, 7), train_trajectories - 1)
    )

    if split == "validation":
        u_val = np.asarray(systems_lib.random_control(k_val, num_samples - 1, m, u_max=u_max, hold=hold))
        source = systems_lib.simulate(system, np.asarray(x0, np.float64), u_val, dt)
        k_eval = jax.random.fold_in(k_val, 1)
    elif split == "test":
        source = x
    else:
        raise DataError(f"split must be 'test' or 'validation', got {split!r}")
    if eval_ics == "dataset_tail":
        ics = source[-num_eval:]
    elif eval_ics == "window_tail":
        ics = source[max(n_train - num_eval, 0) : n_train]
    else:
        raise DataError(f"eval_ics must be 'dataset_tail' or 'window_tail', got {eval_ics!r}")
    keys = jax.random.split(k_eval, ics.shape[0])
    eval_u = np.stack([np.asarray(systems_lib.random_control(k, eval_steps - 1, m, u_max=u_max, hold=hold)) for k in keys])
    eval_x = systems_lib.simulate(system, ics, eval_u, dt)
    info = {
        "system": system.name,
        "noise_variance": variance,
        "snr_db": snr_db,
        "split": split,
        "train_trajectories": train_trajectories,
    }
    return Dataset(
        y_train=y_train,
        u_train=u_train,
        scaler=Scaler.fit(np.concatenate([y_train, *(y for y, _ in extra)]), per_channel_scaling),
        state_basis=q,
        dt=dt,
        eval_y=eval_x @ q.T,
        eval_u=eval_u,
        info=info,
        extra_train=extra,
    )


def _extra_trajectory(system, key, x_first, q, *, n_train, dt, u_max, hold, variance):
    """One more noisy training trajectory `(y, u)` from a random state in the box of `x_first`."""
    k_x0, k_u, k_noise = jax.random.split(key, 3)
    low, high = x_first.min(axis=0), x_first.max(axis=0)
    with jax.enable_x64(True):
        x0 = low + (high - low) * np.asarray(jax.random.uniform(k_x0, low.shape, dtype=jnp.float64))
    u = np.asarray(systems_lib.random_control(k_u, n_train - 1, system.input_dim, u_max=u_max, hold=hold), np.float64)
    y = systems_lib.simulate(system, x0, u, dt) @ q.T + gaussian_noise(k_noise, (n_train, q.shape[0]), variance)
    return y, u


# ---------------------------------------------------------------- training windows


@dataclasses.dataclass(frozen=True)
class Windows:
    """For every start index i of the fit window: `y (N, K+1, n)`, `u (N, K, m)`, `mask (N, K+1)`.

    `y[i, k]` is the observation at time i + k, `u[i, k]` the input on [t_{i+k}, t_{i+k+1}), and
    `mask[i, k]` says whether time i + k lies inside the training data (zeros where it does not).
    """

    y: np.ndarray
    u: np.ndarray
    mask: np.ndarray


def training_windows(y: np.ndarray, u: np.ndarray, horizon: int) -> Windows:
    """Windows of `horizon` steps after every start index of `y (T, n)` under `u (T-1, m)`."""
    t, n = y.shape
    m = u.shape[1]
    y_pad = np.concatenate([y, np.zeros((horizon, n), y.dtype)])
    u_pad = np.concatenate([u, np.zeros((horizon + 1, m), u.dtype)])
    idx = np.arange(t)[:, None] + np.arange(horizon + 1)[None, :]
    return Windows(y=y_pad[idx], u=u_pad[idx[:, :horizon]], mask=idx < t)


def num_blocks(n_train: int, batch_size: int) -> int:
    """Batches per epoch: non-overlapping blocks of `batch_size` start indices (a partial tail is dropped)."""
    return n_train // batch_size


def dataset_windows(dataset: Dataset, horizon: int, batch_size: int) -> Windows:
    """The scaled training windows of every trajectory, each cut to whole batches and stacked, so
    that block b of an epoch is `batch_size` consecutive windows of one trajectory."""
    parts = []
    for y, u in dataset.train_trajectories:
        w = training_windows(dataset.scaler.scale(y), u, horizon)
        keep = num_blocks(y.shape[0], batch_size) * batch_size
        parts.append(Windows(w.y[:keep], w.u[:keep], w.mask[:keep]))
    return Windows(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("y", "u", "mask")))


def block_starts(block: int, batch_size: int) -> np.ndarray:
    """Start indices of one contiguous batch."""
    return block * batch_size + np.arange(batch_size)


# ---------------------------------------------------------------- user trajectory files

_REQUIRED = ("y", "u", "dt")
_OPTIONAL = ("test_y0", "test_u", "test_y")


def _numeric(name: str, a) -> np.ndarray:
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
    out = {k: _numeric(k, arrays[k]) for k in arrays}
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
