"""Lifts: what the latent state contains.

- `MLPLift` (the paper's encoder): `latent_dim` learned features, an MLP of the scaled measurement.
- `DictionaryLift`: the classical dictionary of EDMDc beside (optionally) the learned features:
  a constant coordinate, the measurement's linear projection onto its principal components (the
  state-inclusive lift of Korda and Mezic, 2018) and their monomials up to a degree (Williams et
  al., 2015), then the learned features. With the constant, `u_i B_i z` holds an input term, so
  the bilinear model contains EDMDc's linear predictor `psi+ = A psi + B u` as a special case;
  the dictionary's rank and degree are cross-validated as EDMDc's are, on the training data.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np

from tcblran_jax.pieces.base import FitData, Lift, add_row
from tcblran_jax.pieces.mlp import MLP

CLASSICAL = ("edmdc", "bilinear_edmd")  # the peers whose dictionary (and fit) a DictionaryLift takes


def encoder(spec) -> MLP:
    return MLP(spec.obs_dim, spec.hidden, spec.depth, spec.latent_dim)


@dataclasses.dataclass(frozen=True)
class MLPLift(Lift):
    """The paper's encoder: `obs_dim -> hidden (tanh) x depth -> latent_dim`."""

    def size(self, spec) -> int:
        return spec.latent_dim

    def init(self, spec, key, fitted):
        return encoder(spec).init_params(key)

    def __call__(self, spec, params, y):
        return encoder(spec).run(params, y)


@dataclasses.dataclass(frozen=True)
class DictionaryLift(Lift):
    """`z = [1, x_pca, monomials of x_pca of degree 2..degree, learned features]`.

    `x_pca = (y_raw - mean) @ basis / scale` are the `rank` leading principal coordinates of the
    training measurements, as the `classical` peer computes them (`edmdc` or `bilinear_edmd`); a
    `rank` or `degree` of None is that peer's cross-validated choice (its CV on the training data).
    `rank=0` keeps no dictionary but the constant. `learned=False` leaves the learned features out
    (the classical model alone). The dictionary is fixed: the optimiser leaves it alone.
    """

    rank: int | None = None
    degree: int | None = None
    constant: bool = True
    learned: bool = True
    classical: str = "edmdc"

    def __post_init__(self):
        for name in ("rank", "degree"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 0):
                raise ValueError(f"{name}={value!r} must be an int >= 0 or null (cross-validated)")
        if self.degree == 0:
            raise ValueError("degree=0: use rank=0 for no dictionary but the constant")
        if self.classical not in CLASSICAL:
            raise ValueError(f"classical={self.classical!r}; allowed: {list(CLASSICAL)}")
        if not (self.constant or self.rank != 0 or self.learned):
            raise ValueError("the latent would be empty: keep the constant, a rank > 0 or the learned features")

    has_constants = True

    @property
    def constant_index(self):
        return 0 if self.constant else None

    @property
    def resolved(self) -> bool:
        return self.rank is not None and (self.rank == 0 or self.degree is not None)

    def dictionary_size(self) -> int:
        """The dictionary's coordinates, the constant included (needs a resolved rank and degree)."""
        if not self.resolved:
            raise ValueError("the dictionary's rank and degree are chosen on the training data (DictionaryLift.fit)")
        terms = 1 if self.rank == 0 else math.comb(self.rank + self.degree, self.degree)
        return terms - (0 if self.constant else 1)

    def size(self, spec) -> int:
        return self.dictionary_size() + (spec.latent_dim if self.learned else 0)

    def fit(self, spec, data: FitData):
        """The classical peer fitted on the raw training data (its CV chooses what is None), and the
        affine map from the scaled measurement to its principal coordinates."""
        from tcblran_jax import peers

        if self.rank == 0:
            return dataclasses.replace(self, degree=self.degree or 1), {}
        fit = peers.PEERS[self.classical]
        model = fit(data.ys[0], data.us[0], rank=self.rank, degree=self.degree, ridge=None,
                    extra=tuple(zip(data.ys[1:], data.us[1:])))
        # x_pca = (y_raw - mean) @ basis / scale with y_raw = (y + 1) span / 2 + low, y the scaled measurement
        half = np.broadcast_to(np.asarray(data.span, np.float64) / 2.0, (spec.obs_dim,))
        weight = half[:, None] * model.basis / model.scale
        bias = (half + np.broadcast_to(data.low, (spec.obs_dim,)) - model.mean) @ model.basis / model.scale
        resolved = dataclasses.replace(self, rank=int(model.rank), degree=int(model.degree))
        # ... and back: y = 2 (mean + scale x_pca @ basis.T - low) / span - 1, a linear readout of the coordinates
        readout = {"weight": model.scale * model.basis.T / half[None],
                   "bias": (model.mean - np.broadcast_to(data.low, (spec.obs_dim,))) / half - 1.0}
        a, b = classical_operators(spec, model)
        return resolved, {"weight": weight, "bias": bias, "readout": readout, "operator": {"A": a, "B": b}}

    def init(self, spec, key, fitted):
        if not self.resolved:
            raise ValueError("DictionaryLift.init needs the rank and degree its fit resolved")
        params = {}
        if self.rank:  # (no zero-size arrays: orbax saves none)
            params["dictionary"] = {"weight": jnp.zeros((spec.obs_dim, self.rank)), "bias": jnp.zeros((self.rank,))}
            if fitted:
                params["dictionary"] = {k: jnp.asarray(fitted[k], jnp.float32) for k in ("weight", "bias")}
        if self.learned:
            params["net"] = encoder(spec).init_params(key)
        return params

    def __call__(self, spec, params, y):
        if self.rank:
            d = jax.lax.stop_gradient(params["dictionary"])
            parts = [monomials(add_row(y @ d["weight"], d["bias"]), self.degree)]
        else:
            parts = [jnp.ones(y.shape[:-1] + (1,), y.dtype)]
        if not self.constant:
            parts[0] = parts[0][..., 1:]
        if self.learned:
            parts.append(encoder(spec).run(params["net"], y))
        return jnp.concatenate(parts, axis=-1)

    def frozen(self, params):
        return {k: jax.tree.map(lambda _: k == "dictionary", v) for k, v in params.items()}


def classical_operators(spec, model) -> tuple[np.ndarray, np.ndarray]:
    """The classical peer's `A (p, p)` and `B (m, p, p)` in the bilinear form on its dictionary (the
    constant at index 0): EDMDc's `B u` becomes `u_i B_i` acting on the constant."""
    a = np.asarray(model.A)
    if np.ndim(model.B) == 3:  # bilinear EDMD
        return a, np.asarray(model.B)
    b = np.zeros((spec.input_dim, a.shape[0], a.shape[0]))
    b[:, :, 0] = np.asarray(model.B).T  # EDMDc's B (p, m): input i's column of B_i is the constant's
    return a, b


def monomials(x, degree: int):
    """`[1, x, degree-2 terms, ...]` of `x (..., r)`, in the order of `peers.monomial_dictionary`
    (combinations with replacement of increasing degree)."""
    r = x.shape[-1]
    blocks = [jnp.ones(x.shape[:-1] + (1,), x.dtype)]
    if r == 0:
        return blocks[0]
    blocks.append(x)
    for d in range(2, degree + 1):
        terms = np.array(list(itertools.combinations_with_replacement(range(r), d)))  # (T, d)
        term = x[..., terms[:, 0]]  # the product of each term's factors, left to right, one gather each:
        for k in range(1, d):  # one small program where a product per term was hundreds of scalar ops
            term = term * x[..., terms[:, k]]
        blocks.append(term)
    return jnp.concatenate(blocks, axis=-1)
