"""The interfaces of the model's pieces, and the training data some of them are fitted on.

Every method takes the `ModelSpec` first (its sizes: `obs_dim`, `input_dim`, `latent_dim`, `hidden`,
`depth`, ...; `spec.latent_size` is the latent's full size, `lift.size(spec)`), then the piece's own
parameters. Shapes depend on the spec alone, never on the data, so a run's parameters can be read
back from its spec (`jax.eval_shape` of `init` with no data).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

Params = Any


class Encoded(NamedTuple):
    """The training trajectories through a lift: latents `zs[i] (T_i, N)`, scaled measurements
    `ys[i] (T_i, n)` and inputs `us[i] (T_i - 1, m)` (JAX arrays)."""

    zs: tuple
    ys: tuple
    us: tuple


class FitData(NamedTuple):
    """The training trajectories a piece may be fitted on: raw `ys[i] (T_i, n)`, `us[i] (T_i - 1, m)`,
    and the scaler's `low`, `span` (the model works on `2 (y - low) / span - 1`)."""

    ys: tuple
    us: tuple
    low: np.ndarray
    span: np.ndarray

    def scaled(self) -> tuple:
        return tuple(2.0 * (y - self.low) / self.span - 1.0 for y in self.ys)


@dataclasses.dataclass(frozen=True)
class Lift:
    """What the latent state contains: `__call__(spec, params, y (..., n)) -> z (..., size)` from the
    scaled measurement.

    `fit` runs once on the host before training (numpy: it may resolve options from the data, such
    as a cross-validated dictionary, and return constants for `init`); `init` is jitted per seed.
    `constant` is the index of a coordinate that is always 1 (None: none): an operator keeps its
    row fixed, and `u_i B_i z` then holds an input term `u_i B_i[:, constant]`.
    """

    constant_index = None
    has_constants = False  # True where `frozen` marks some of its parameters as constants

    def size(self, spec) -> int:
        raise NotImplementedError

    def check(self, spec) -> None:
        """Refuse (a `ValueError`) a spec this piece cannot serve."""

    def fit(self, spec, data: FitData) -> tuple["Lift", dict]:
        """This lift with its options resolved on `data`, and what `init` and the other pieces'
        `init` need of that fit (numpy arrays; the key "classical" holds a classical peer's model)."""
        return self, {}

    def init(self, spec, key: jax.Array, fitted: dict | None) -> Params:
        raise NotImplementedError

    def __call__(self, spec, params: Params, y):
        raise NotImplementedError

    def frozen(self, params: Params):
        """A pytree of bools like `params`: True where a leaf is a constant the optimiser leaves alone."""
        return jax.tree.map(lambda _: False, params)


@dataclasses.dataclass(frozen=True)
class Readout:
    """The measurement from the latent: `__call__(spec, params, z (..., N)) -> y (..., spec.obs_dim)`.

    `init` gets the lift's fit (`fitted`) and, where training data is given, its initial latents
    (`encoded`: an `Encoded`). `fold(spec, params, matrix (n, d))` returns `(spec', params')` of a
    readout whose output is `readout(z) @ matrix` (the MPC's states, without unscaling's offset),
    or None where it cannot: the MPC then applies the matrix after the readout.
    """

    has_constants = False
    uses_data = False  # True where `init` reads the training data's latents (`encoded`)

    def check(self, spec) -> None:
        """Refuse (a `ValueError`) a spec this piece cannot serve."""

    def init(self, spec, key: jax.Array, fitted: dict | None, encoded) -> Params:
        raise NotImplementedError

    def __call__(self, spec, params: Params, z):
        raise NotImplementedError

    def fold(self, spec, params: Params, matrix):
        return None

    def frozen(self, params: Params):
        return jax.tree.map(lambda _: False, params)


@dataclasses.dataclass(frozen=True)
class Operator:
    """How the latent operators `{"A": (N, N), "B": (m, N, N)}` are obtained.

    `init` gives them before training (from the lift's fit and, where training data is given, the
    initial latents `encoded`); `for_batch(spec, params, encode, batch)` the parameters a
    training batch's rollout uses (the default: `params` as they are; a least-squares operator
    refits A and B on the batch's latents); `project(spec, params, encode, batch)` runs after every
    update (it keeps a constant coordinate's row; a least-squares operator stores the batch's fit);
    `finalize` runs once after training (a refit on all the training data). Prediction always uses
    the stored `params["A"], params["B"]`.
    """

    solves = False  # True where it solves linear systems (LAPACK): training then runs on one host device
    uses_data = False  # True where `init` reads the training data's latents (`encoded`)
    refits = False  # True where `finalize` changes the parameters
    stores_fit = False  # True where `project` only stores the fit `for_batch` redoes: then only an epoch's last step runs it

    def check(self, spec) -> None:
        """Refuse (a `ValueError`) a spec this piece cannot serve."""

    def init(self, spec, key_a: jax.Array, key_b: jax.Array, fitted: dict | None, encoded) -> Params:
        raise NotImplementedError

    def for_batch(self, spec, params: Params, encode, batch) -> Params:
        return params

    def project(self, spec, params: Params, encode, batch) -> Params:
        """The parameters after an optimiser update on `batch` (`encode(y)` the updated lift)."""
        return params

    def finalize(self, spec, params: Params, encoded) -> Params:
        return params

    def frozen(self, params: Params):
        """`{"A": bool, "B": bool}`: True where the optimiser leaves the operator alone."""
        return {"A": False, "B": False}

    @property
    def has_constants(self) -> bool:
        return any(self.frozen(None).values())


@dataclasses.dataclass(frozen=True)
class Term:
    """An extra loss term: `__call__(spec, params, batch, z, y_hat) -> scalar`, added with `weight`.

    `z (M, K+1, N)` are the batch's latent rollouts and `y_hat (M, k_m+1, n)` their readouts, so a
    term shares the forward pass; `params` are those the rollout used.
    """

    weight: float = 1.0

    def __call__(self, spec, params: Params, batch, z, y_hat):
        raise NotImplementedError


def add_row(x, row):
    """`x (..., k) + row (k,)`, broadcast explicitly (the tests forbid implicit rank promotion)."""
    return x + jnp.expand_dims(row, tuple(range(x.ndim - 1)))
