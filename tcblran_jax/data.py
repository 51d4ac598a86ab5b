"""Datasets: the orthogonal lift, SNR noise, min-max scaling, the simulated dataset and its splits."""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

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
    return orthonormal_columns(g)


def orthonormal_columns(g: np.ndarray) -> np.ndarray:
    """The Q of `g`'s reduced QR factorisation."""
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
    choose the evaluation initial conditions (see `initial_rows`); each gets its own inputs.
    `signal` is the training inputs' waveform (`systems.random_control`); another than the paper's
    uniform one trains on its own trajectory from `x0`, so that the dataset trajectory, and the
    test set from its tail, are the same whatever the training excitation. The random draws come
    from `dataset_draws`.
    """
    if not 2 <= n_train <= num_samples:
        raise DataError(f"n_train={n_train} must lie in [2, num_samples={num_samples}]")
    if split not in ("test", "validation"):
        raise DataError(f"split must be 'test' or 'validation', got {split!r}")
    ics = initial_rows(eval_ics, num_samples, num_eval=num_eval, n_train=n_train)
    uniform = signal == "uniform"
    plan = DrawPlan(lift_dim, system.state_dim, system.input_dim, num_samples, n_train, u_max, hold, uniform,
                    snr_db is not None or not uniform, split, ics.stop - ics.start, eval_steps)
    with jax.enable_x64(True):  # the lift's and the noise's draws are float64 (the inputs float32 regardless)
        draws = dataset_draws(key, plan=plan)
    q = orthonormal_columns(np.asarray(draws.lift))
    inputs = functools.partial(systems_lib.random_control, input_dim=system.input_dim, u_max=u_max, hold=hold,
                               signal=signal)  # the training inputs' waveform
    u = np.asarray(draws.u, np.float64)
    x = systems_lib.simulate(system, np.asarray(x0, np.float64), u, dt)
    y_clean = x @ q.T
    variance = 0.0 if snr_db is None else noise_variance(y_clean, snr_db)
    if uniform:
        y_train = y_clean if snr_db is None else y_clean + np.sqrt(variance) * np.asarray(draws.noise)
        y_train, u_train = np.array(y_train[:n_train], np.float64), u[: n_train - 1]
    else:
        u_train = np.asarray(inputs(draws.train_key, n_train - 1), np.float64)
        y_train = systems_lib.simulate(system, np.asarray(x0, np.float64), u_train, dt) @ q.T
        y_train = y_train + np.sqrt(variance) * np.asarray(draws.noise)
    more = functools.partial(extra_trajectories, system, x_first=x[:n_train], q=q, dt=dt, variance=variance,
                             inputs=inputs)
    # none wanted, no key derived (each eager key op is a small program compiled at a cold start)
    extra = more(jax.random.fold_in(key, 7), count=train_trajectories - 1) if train_trajectories > 1 else ()
    stop = more(jax.random.fold_in(key, 13), count=stop_trajectories) if stop_trajectories else ()
    source = x if split == "test" else systems_lib.simulate(system, x[0], np.asarray(draws.u_val), dt)
    eval_u = np.asarray(draws.eval_u)
    eval_x = systems_lib.simulate(system, source[ics], eval_u, dt)
    info = {"system": system.name, "noise_variance": variance, "snr_db": snr_db, "split": split,
            "train_trajectories": train_trajectories} | ({"stop_trajectories": stop_trajectories} if stop else {}) \
        | ({"signal": signal} if signal != "uniform" else {})
    scaler = Scaler.fit(np.concatenate([y_train, *(y for y, _ in extra)]), per_channel_scaling)
    return Dataset(y_train=y_train, u_train=u_train, scaler=scaler, state_basis=q, dt=dt, eval_y=eval_x @ q.T,
                   eval_u=eval_u, info=info, extra_train=extra, stop_train=stop)


def initial_rows(eval_ics: str, length: int, *, num_eval: int, n_train: int) -> slice:
    """The rows of a trajectory of `length` states the evaluation starts from: the paper's last
    `num_eval` states of the dataset (`dataset_tail`), or of the fit window (`window_tail`). The
    trajectory is the dataset's own for the test split, a second one under its own inputs for the
    validation split."""
    if eval_ics == "dataset_tail":
        return slice(length - min(num_eval, length), length)
    if eval_ics == "window_tail":
        return slice(max(n_train - num_eval, 0), n_train)
    raise DataError(f"eval_ics must be 'dataset_tail' or 'window_tail', got {eval_ics!r}")


class DrawPlan(NamedTuple):
    """The shapes and settings of a simulated dataset's random draws (static: one program per plan)."""

    lift_dim: int
    state_dim: int
    input_dim: int
    num_samples: int
    n_train: int
    u_max: float
    hold: int
    uniform: bool  # the training inputs are the dataset trajectory's (the paper's uniform signal)
    noise: bool  # a noise draw for the training trajectory
    split: str
    num_ics: int
    eval_steps: int


class Draws(NamedTuple):
    """A simulated dataset's random draws, all but its extra trajectories'."""

    lift: jax.Array  # N(0, 1) (lift_dim, state_dim), float64: `orthonormal_columns`' input
    u: jax.Array  # the dataset trajectory's inputs (num_samples - 1, m)
    noise: jax.Array | None  # N(0, 1) float64 of the training trajectory's noise (None: clean and uniform)
    train_key: jax.Array | None  # the key of another signal's own training inputs (drawn outside the program)
    u_val: jax.Array | None  # the validation split's trajectory's inputs (num_samples - 1, m)
    eval_u: jax.Array  # the evaluation trajectories' inputs (num_ics, eval_steps - 1, m)


@functools.partial(jax.jit, static_argnames=("plan",))
def dataset_draws(key: jax.Array, *, plan: DrawPlan) -> Draws:
    """Every draw of `simulated_dataset` from its key, as one compiled program: the same bits as
    drawn one by one (threefry is integer arithmetic, the transforms elementwise), where eager draws
    compiled a small program per function and shape, 1-2 s of a cold run's start."""
    k_lift, k_u, k_noise, k_eval, k_val = jax.random.split(key, 5)
    inputs = functools.partial(systems_lib.random_control, input_dim=plan.input_dim, u_max=plan.u_max, hold=plan.hold)
    noise_rows = plan.num_samples if plan.uniform else plan.n_train  # the uniform signal's noise is cut to its window
    if plan.split == "validation":
        k_eval = jax.random.fold_in(k_val, 1)
    return Draws(
        lift=jax.random.normal(k_lift, (plan.lift_dim, plan.state_dim), jnp.float64),
        u=inputs(k_u, plan.num_samples - 1),
        noise=jax.random.normal(k_noise, (noise_rows, plan.lift_dim), jnp.float64) if plan.noise else None,
        # a multisine's sines and sums, fused into this program, would differ from op by op in the last bits
        train_key=None if plan.uniform else jax.random.fold_in(k_u, 1),
        u_val=inputs(k_val, plan.num_samples - 1) if plan.split == "validation" else None,
        eval_u=jax.vmap(lambda k: inputs(k, plan.eval_steps - 1))(jax.random.split(k_eval, plan.num_ics)),
    )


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
