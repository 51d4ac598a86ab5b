"""Readouts: the measurement from the latent state.

- `MLPReadout` (the paper's decoder): `latent -> hidden (tanh) x depth -> obs_dim`.
- `LinearReadout`: `y = z @ C + c`, a matrix (Korda and Mezic's linear readout of a state-inclusive
  lift), started from the classical model's readout of its state coordinates, from a least-squares
  fit on the initial latents of the training data, or from zero.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from tcblran_jax.pieces.base import Readout, add_row
from tcblran_jax.pieces.mlp import MLP
from tcblran_jax.pieces.solve import ridge_solve

STARTS = ("classical", "lstsq", "zero")


def decoder(spec) -> MLP:
    return MLP(spec.latent_size, spec.hidden, spec.depth, spec.obs_dim)


@dataclasses.dataclass(frozen=True)
class MLPReadout(Readout):
    """The paper's decoder."""

    def init(self, spec, key, fitted, encoded):
        return decoder(spec).init_params(key)

    def __call__(self, spec, params, z):
        return decoder(spec).run(params, z)

    def fold(self, spec, params, matrix):
        last = f"dense{spec.depth}"
        layer = params[last]
        folded = dict(params) | {last: {"kernel": (layer["kernel"] @ matrix).astype(jnp.float32),
                                        "bias": (layer["bias"] @ matrix).astype(jnp.float32)}}
        return dataclasses.replace(spec, obs_dim=matrix.shape[1]), folded


@dataclasses.dataclass(frozen=True)
class LinearReadout(Readout):
    """`y = z @ C + c`; `start`: "classical" (the dictionary lift's exact readout of its state
    coordinates, zero elsewhere: with a classical operator start the model is the classical one),
    "lstsq" (ridge least squares of the scaled training measurements on their initial latents,
    relative ridge `ridge`) or "zero"."""

    start: str = "classical"
    ridge: float = 1e-6  # relative (solve.ridge_solve); far below it float32 normal equations break down

    def __post_init__(self):
        if self.start not in STARTS:
            raise ValueError(f"start={self.start!r}; allowed: {list(STARTS)}")
        if not (self.ridge >= 0):
            raise ValueError(f"ridge={self.ridge!r} must be >= 0")

    @property
    def uses_data(self) -> bool:
        return self.start == "lstsq"

    def check(self, spec):
        if self.start == "classical" and not getattr(spec.lift, "rank", 0):
            raise ValueError("LinearReadout(start=classical) reads out a classical dictionary: it needs a DictionaryLift "
                             "with state coordinates (rank > 0); use start=lstsq or start=zero otherwise")

    def init(self, spec, key, fitted, encoded):
        shape = (spec.latent_size, spec.obs_dim)
        if self.start == "classical" and fitted:
            r, first = fitted["readout"], 1 if spec.lift.constant_index == 0 else 0
            weight = jnp.zeros(shape).at[first : first + r["weight"].shape[0]].set(r["weight"])
            return {"C": weight.astype(jnp.float32), "c": jnp.asarray(r["bias"], jnp.float32)}
        if self.start == "lstsq" and encoded is not None:
            z, y = jnp.concatenate(encoded.zs), jnp.concatenate(encoded.ys)
            if spec.lift.constant_index is not None:  # the constant coordinate is the bias already
                return {"C": ridge_solve(z, y, self.ridge), "c": jnp.zeros((spec.obs_dim,))}
            w = ridge_solve(jnp.concatenate([z, jnp.ones((z.shape[0], 1), z.dtype)], axis=1), y, self.ridge)
            return {"C": w[:-1], "c": w[-1]}
        return {"C": jnp.zeros(shape), "c": jnp.zeros((spec.obs_dim,))}

    def __call__(self, spec, params, z):
        return add_row(z @ params["C"], params["c"])

    def fold(self, spec, params, matrix):
        folded = {"C": (params["C"] @ matrix).astype(jnp.float32), "c": (params["c"] @ matrix).astype(jnp.float32)}
        return dataclasses.replace(spec, obs_dim=matrix.shape[1]), folded
