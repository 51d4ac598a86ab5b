"""Datasets: the orthogonal lift, SNR noise, min-max scaling, the simulated dataset and its splits."""

from __future__ import annotations

import dataclasses
import functools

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
    """`mean(y_clean**2) / 10**(snr_db/10)`: one scalar over every entry; a non-finite one is a `DataError`."""
    with np.errstate(over="ignore"):
        power = np.mean(np.square(y_clean))
    variance = float(power / 10.0 ** (snr_db / 10.0))
    if not np.isfinite(variance):
        raise DataError(f"noise.snr_db={snr_db}: the noise variance is not finite for this data (mean(y^2) = {power:.3g})")
    return variance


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
        if not np.all(np.isfinite(y)):
            raise DataError("y: the training data is not finite after noise (is noise.snr_db too low for its size?)")
        axis = 0 if per_channel else None
        low, high = np.min(y, axis=axis), np.max(y, axis=axis)
        span = high - low
        if not np.all(np.isfinite(span)):
            raise DataError("y: the range of the training data overflows float64")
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
    stop_train: tuple = ()  # held-out trajectories `((y, u), ...)` like the training ones: early stopping's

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
    stop_trajectories: int = 0,
    signal: str = "uniform",
) -> Dataset:
    """Simulate, lift, add noise, scale on the fit window, and build the evaluation set
    (docs/method.md §3-5).

    `train_trajectories > 1` adds trajectories of `n_train` samples (see `extra_trajectories`); the
    first trajectory and the evaluation sets are unchanged. `stop_trajectories` more, drawn alike
    with their own key, are held out for early stopping (`stop_train`). `split` and `eval_ics`
    choose the evaluation initial conditions (see `evaluation_set`). `signal` is the training
    inputs' waveform (`systems.random_control`); another than the paper's uniform one trains on its
    own trajectory from `x0`, so that the dataset trajectory, and the test set from its tail, are
    the same whatever the training excitation.
    """
    if not 2 <= n_train <= num_samples:
        raise DataError(f"n_train={n_train} must lie in [2, num_samples={num_samples}]")
    k_lift, k_u, k_noise, k_eval, k_val = jax.random.split(key, 5)
    inputs = functools.partial(systems_lib.random_control, input_dim=system.input_dim, u_max=u_max, hold=hold)
    q = lift_matrix(k_lift, lift_dim, system.state_dim)
    u = np.asarray(inputs(k_u, num_samples - 1), np.float64)
    x = systems_lib.simulate(system, np.asarray(x0, np.float64), u, dt)
    y_clean = x @ q.T
    variance = 0.0 if snr_db is None else noise_variance(y_clean, snr_db)
    if signal == "uniform":
        y_train, u_train = add_noise(k_noise, y_clean, snr_db)[:n_train], u[: n_train - 1]
    else:
        u_train = np.asarray(inputs(jax.random.fold_in(k_u, 1), n_train - 1, signal=signal), np.float64)
        y_train = systems_lib.simulate(system, np.asarray(x0, np.float64), u_train, dt) @ q.T
        y_train = y_train + gaussian_noise(k_noise, y_train.shape, variance)
    train_inputs = functools.partial(inputs, signal=signal)
    extra = extra_trajectories(system, jax.random.fold_in(key, 7), x[:n_train], q, count=train_trajectories - 1,
                               dt=dt, inputs=train_inputs, variance=variance)
    stop = extra_trajectories(system, jax.random.fold_in(key, 13), x[:n_train], q, count=stop_trajectories,
                              dt=dt, inputs=train_inputs, variance=variance)
    source, k_eval = split_source(system, split, x, k_eval, k_val, dt=dt, inputs=inputs)
    eval_x, eval_u = evaluation_set(system, source, k_eval, num_eval=num_eval, n_train=n_train, eval_ics=eval_ics,
                                    eval_steps=eval_steps, dt=dt, inputs=inputs)
    info = {"system": system.name, "noise_variance": variance, "snr_db": snr_db, "split": split,
            "train_trajectories": train_trajectories} | ({"stop_trajectories": stop_trajectories} if stop else {}) \
        | ({"signal": signal} if signal != "uniform" else {})
    scaler = Scaler.fit(np.concatenate([y_train, *(y for y, _ in extra)]), per_channel_scaling)
    return Dataset(y_train=y_train, u_train=u_train, scaler=scaler, state_basis=q, dt=dt, eval_y=eval_x @ q.T,
                   eval_u=eval_u, info=info, extra_train=extra, stop_train=stop)


def split_source(system, split: str, x, k_test, k_val, *, dt, inputs):
    """The trajectory a split's initial conditions come from, and the key of their inputs: the
    training trajectory `x` for `test`; for `validation`, a second one from `x[0]` under its own inputs."""
    if split == "test":
        return x, k_test
    if split == "validation":
        return systems_lib.simulate(system, x[0], np.asarray(inputs(k_val, x.shape[0] - 1)), dt), jax.random.fold_in(k_val, 1)
    raise DataError(f"split must be 'test' or 'validation', got {split!r}")


def evaluation_set(system, source_x, key, *, num_eval, n_train, eval_ics, eval_steps, dt, inputs):
    """Clean evaluation trajectories `(x (N, K+1, d), u (N, K, m))` from initial states of `source_x`.

    The paper's initial conditions are the last `num_eval` states of the dataset (`dataset_tail`),
    or of the fit window (`window_tail`); `source_x` is the training trajectory for the test split
    and a second trajectory with its own inputs for the validation split. Each gets its own inputs.
    """
    if eval_ics == "dataset_tail":
        ics = source_x[-num_eval:]
    elif eval_ics == "window_tail":
        ics = source_x[max(n_train - num_eval, 0) : n_train]
    else:
        raise DataError(f"eval_ics must be 'dataset_tail' or 'window_tail', got {eval_ics!r}")
    eval_u = np.stack([np.asarray(inputs(k, eval_steps - 1)) for k in jax.random.split(key, ics.shape[0])])
    return systems_lib.simulate(system, ics, eval_u, dt), eval_u


def extra_trajectories(system, key, x_first, q, *, count, dt, inputs, variance) -> tuple:
    """`count` more noisy training trajectories `((y, u), ...)` of `len(x_first)` samples.

    Each starts from a state drawn uniformly in the box spanned by the first trajectory's training
    states `x_first`, under its own random inputs, with noise of the first trajectory's `variance`
    (the same sensor).
    """
    return tuple(_extra_trajectory(system, k, x_first, q, dt=dt, inputs=inputs, variance=variance)
                 for k in jax.random.split(key, count))


def _extra_trajectory(system, key, x_first, q, *, dt, inputs, variance):
    k_x0, k_u, k_noise = jax.random.split(key, 3)
    low, high = x_first.min(axis=0), x_first.max(axis=0)
    with jax.enable_x64(True):
        x0 = low + (high - low) * np.asarray(jax.random.uniform(k_x0, low.shape, dtype=jnp.float64))
    n_train = x_first.shape[0]
    u = np.asarray(inputs(k_u, n_train - 1), np.float64)
    y = systems_lib.simulate(system, x0, u, dt) @ q.T + gaussian_noise(k_noise, (n_train, q.shape[0]), variance)
    return y, u
