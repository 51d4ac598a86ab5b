"""The trained model as a product: a run's seeds, scaler and metadata as one immutable pytree.

`LearnedModel` predicts in data units. Its methods are pure functions of the model and their array
arguments (jit, vmap and grad them); by default they compute in float32. Under `jax.enable_x64`,
raw inputs are scaled and predictions unscaled in float64 around the float32 rollout, exactly as
`evaluate.predict` does. `loading.load_run` builds one from a run folder, `export.load_model`
from an `.npz` export.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from tcblran_jax import evaluate as eval_lib
from tcblran_jax import model as model_lib
from tcblran_jax.config import ConfigError
from tcblran_jax.data import DataError, Scaler

ENSEMBLES = ("mean", "median")
FORMAT = "tcblran-learned-model"


@functools.partial(jax.tree_util.register_dataclass, data_fields=["params", "low", "span"],
                   meta_fields=["spec", "diverged", "system", "reencode_every", "config_json"])
@dataclasses.dataclass(frozen=True, eq=False)
class LearnedModel:
    """S trained seeds of one run: `params` stacked per seed, the min-max scaler (`low`, `span`,
    scalar or `(n,)`), which seeds diverged in training, and the run's metadata (static)."""

    spec: model_lib.ModelSpec
    params: Any
    low: Any
    span: Any
    diverged: tuple[bool, ...]
    system: str = ""
    reencode_every: int | None = None  # the run's `model.reencode_every`, honoured by `predict`
    config_json: str = "{}"  # the recorded config, as sorted JSON (hashable)

    @property
    def num_seeds(self) -> int:
        return len(self.diverged)

    @property
    def A(self):
        """`(S, N_l, N_l)`."""
        return self.params["A"]

    @property
    def B(self):
        """`(S, m, N_l, N_l)`."""
        return self.params["B"]

    @property
    def config(self) -> dict:
        """The run's recorded config (a fresh dict)."""
        return json.loads(self.config_json)

    @property
    def scaler(self) -> Scaler:
        return Scaler(np.asarray(self.low), np.asarray(self.span))

    @property
    def dt(self) -> float:
        return self.spec.dt

    @property
    def obs_dim(self) -> int:
        return self.spec.obs_dim

    @property
    def input_dim(self) -> int:
        return self.spec.input_dim

    @property
    def diverged_seeds(self) -> list[int]:
        """The seeds that diverged in training (kept at their last finite parameters)."""
        return [s for s, gone in enumerate(self.diverged) if gone]

    @property
    def kept(self) -> tuple[int, ...]:
        """The seeds an ensemble is taken over: those that did not diverge (all if every one did)."""
        return eval_lib.kept_seeds(self.diverged)

    def seed(self, s: int) -> "LearnedModel":
        """The one-seed model of seed `s` (its arrays keep a seed axis of length 1)."""
        if not (isinstance(s, (int, np.integer)) and 0 <= s < self.num_seeds):
            raise ConfigError(f"seed={s!r}: the model has seeds 0..{self.num_seeds - 1}")
        one = jax.tree.map(lambda x: x[s : s + 1], self.params)
        return dataclasses.replace(self, params=one, diverged=(self.diverged[s],))

    def predict(self, y0, u, ensemble: str | None = None):
        """Raw `y0 (N, n)` under `u (N, K, m)` -> raw `(S, N, K+1, n)`, or with `ensemble` ("mean",
        "median") `(N, K+1, n)` over the seeds that did not diverge; `y0 (n,)`, `u (K, m)` drop N."""
        how = ensemble_choice(ensemble)
        y0, u = numeric_argument("y0", y0), numeric_argument("u", u)
        single = check_rollout_inputs(self.spec, np.shape(y0), np.shape(u))
        y = _predict(self, jnp.asarray(y0)[None], jnp.asarray(u)[None], how) if single else _predict(self, y0, u, how)
        y = y[..., 0, :, :] if single else y
        warn_non_finite({"y0": y0, "u": u, "the prediction": y})
        return y

    def encode(self, y):
        """Raw `y (..., n)` -> latents per seed `(S, ..., N_l)`."""
        y = numeric_argument("y", y)
        _check_last("y", np.shape(y), self.spec.obs_dim, "n")
        return _encode(self, y)

    def decode(self, z):
        """Latents per seed `z (S, ..., N_l)` -> raw `(S, ..., n)`."""
        z = numeric_argument("z", z)
        shape = np.shape(z)
        _check_last("z", shape, self.spec.latent_size, "N_l")
        if shape[0] != self.num_seeds:
            raise DataError(f"z: shape {shape}, expected the seed axis S={self.num_seeds} first")
        return _decode(self, z)

    def step_matrix(self, u):
        """Input `u (..., m)` -> the latent transition matrix per seed `(S, ..., N_l, N_l)`."""
        u = numeric_argument("u", u)
        _check_last("u", np.shape(u), self.spec.input_dim, "m")
        return _step_matrix(self, u)


# ---------------------------------------------------------------- pure functions underneath


def _lift(a, ndim: int):
    """`a` (scalar or `(n,)`) with leading unit axes up to `ndim` (no implicit rank promotion)."""
    a = jnp.asarray(a)
    return a.reshape((1,) * (ndim - a.ndim) + a.shape)


def scale(model: LearnedModel, y):
    """Raw data -> the model's [-1, 1] coordinates: `2 (y - low) / span - 1`."""
    y = jnp.asarray(y)
    # an opaque divisor: XLA would multiply by the reciprocal of a broadcast span, off the host's division by an ulp
    span = jax.lax.optimization_barrier(jnp.broadcast_to(_lift(model.span, y.ndim), y.shape))
    return 2.0 * (y - _lift(model.low, y.ndim)) / span - 1.0


def unscale(model: LearnedModel, y_scaled):
    """The model's coordinates -> raw data, in the scaler's precision (float64 under x64)."""
    span, low = jnp.asarray(model.span), jnp.asarray(model.low)
    y_scaled = jnp.asarray(y_scaled).astype(jnp.result_type(y_scaled, span))
    return (y_scaled + 1.0) * _lift(span, y_scaled.ndim) / 2.0 + _lift(low, y_scaled.ndim)


def ensemble_of(y, kept: tuple[int, ...], how: str):
    """The mean or element-wise median of `y (S, ...)` over the seeds `kept`."""
    members = y[np.asarray(kept)]
    return jnp.mean(members, axis=0) if how == "mean" else jnp.median(members, axis=0)


@functools.partial(jax.jit, static_argnames=("how",))
def _predict(model: LearnedModel, y0, u, how: str | None):
    y0_scaled = scale(model, y0).astype(jnp.float32)
    y = model_lib.rollout_seeds(model.spec, model.params, y0_scaled, jnp.asarray(u, jnp.float32),
                                reencode_every=model.reencode_every)
    y = unscale(model, y)
    return y if how is None else ensemble_of(y, model.kept, how)


@jax.jit
def _encode(model: LearnedModel, y):
    y_scaled = scale(model, y).astype(jnp.float32)
    return jax.vmap(lambda p: model_lib.encode(model.spec, p, y_scaled))(model.params)


@jax.jit
def _decode(model: LearnedModel, z):
    y_scaled = jax.vmap(functools.partial(model_lib.decode, model.spec))(model.params, z)
    return unscale(model, y_scaled)


@jax.jit
def _step_matrix(model: LearnedModel, u):
    return jax.vmap(lambda p: model_lib.step_matrix(model.spec, p, u))(model.params)


# ---------------------------------------------------------------- checks


def ensemble_choice(ensemble) -> str | None:
    """`None` (each seed), "mean" or "median"; anything else is a `ConfigError`."""
    if ensemble is None:
        return None
    if not isinstance(ensemble, str) or ensemble not in ("none", *ENSEMBLES):
        raise ConfigError(f"ensemble={ensemble!r}; allowed: None, 'mean', 'median'")
    return None if ensemble == "none" else str(ensemble)


def check_rollout_inputs(spec: model_lib.ModelSpec, y0_shape, u_shape) -> bool:
    """Refuse inputs that do not fit the model (a one-line `DataError`); True for one unbatched IC."""
    n, m = spec.obs_dim, spec.input_dim
    single = len(y0_shape) == 1 and len(u_shape) == 2
    batched = len(y0_shape) == 2 and len(u_shape) == 3 and y0_shape[0] == u_shape[0]
    if not (single or batched) or y0_shape[-1] != n or u_shape[-1] != m:
        raise DataError(f"y0 {tuple(y0_shape)} and u {tuple(u_shape)}: expected y0 (N, n={n}) with u (N, K, m={m}), "
                        f"or y0 (n,) with u (K, m)")
    return single


def numeric_argument(name: str, x):
    """`x` as an array of integers or floats (a JAX array, a tracer too, as it is); anything else,
    such as strings, objects or a ragged nesting, is a `DataError` naming the argument `name`."""
    if not isinstance(x, jax.Array):
        try:
            x = np.asarray(x)
        except (TypeError, ValueError):
            raise DataError(f"{name}: not an array of numbers (a ragged nesting?)") from None
    if not (jnp.issubdtype(x.dtype, jnp.integer) or jnp.issubdtype(x.dtype, jnp.floating)):
        raise DataError(f"{name}: dtype {x.dtype}, expected an array of numbers")
    return x


def warn_non_finite(arrays: dict) -> None:
    """A `RuntimeWarning` naming the concrete arrays of `arrays` that hold NaN or Inf (as the
    predict command warns); tracers, under jit or vmap, are not looked at."""
    found = [f"{name} has {count}" for name, a in arrays.items()
             if not isinstance(a, jax.core.Tracer) and (count := _non_finite(a))]
    if found:
        warnings.warn(f"NaN or Inf values: {', '.join(found)} (inputs far outside the training data, or a seed's "
                      f"rollout blew up)", RuntimeWarning, stacklevel=3)


def _non_finite(a) -> int:
    xp = np if isinstance(a, np.ndarray) else jnp  # a NumPy input is counted in its own precision
    return int(np.size(a) - xp.count_nonzero(xp.isfinite(a)))


def _check_last(name: str, shape, size: int, what: str) -> None:
    if len(shape) == 0 or shape[-1] != size:
        raise DataError(f"{name}: shape {tuple(shape)}, expected a last axis of {what}={size}")
