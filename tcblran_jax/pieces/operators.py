"""Operators: how the latent operators `A~, B~_i` of `z+ = (A~ + sum_i u_i B~_i) z` are obtained.

- `FreeOperator` (the paper's): free parameters learned by gradient descent, started from the
  paper's init (`start="random"`) or from the lift's classical model (`start="classical"`: EDMDc's
  or bilinear EDMD's operators on the dictionary, the paper's init on the learned features, zero
  between them, so that with a classical readout the model starts as the classical one).
- `LeastSquaresOperator`: `A~, B~_i` in closed form, ridge least squares on each batch's encoded
  one-step transitions, differentiable, so the lift is trained through the fit (EDMD in the loop of
  a Koopman autoencoder: Otto and Rowley, 2019; Takeishi et al., 2017); optionally refitted once on
  all the training data after training. `form="linear"` fits EDMDc's form (the input enters
  through the constant coordinate only), `"bilinear"` the full bilinear form.

A lift with a constant coordinate keeps it: every operator holds its row at `e_c` (A) and zero (B).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from tcblran_jax.pieces.base import Operator
from tcblran_jax.pieces.solve import ridge_solve

FORMS = ("bilinear", "linear")


def paper_init(spec, key_a, key_b, size: int):
    """A~ = a_scale x the polar factor of N(0, 1/size); B~ ~ N(0, b_init_std^2) (generators under expm)."""
    g = jax.random.normal(key_a, (size, size)) / jnp.sqrt(size)
    u_, _, vt = jnp.linalg.svd(g)
    a = spec.a_scale * (u_ @ vt)
    b = spec.b_init_std * jax.random.normal(key_b, (spec.input_dim, size, size))
    if spec.discretization == "expm":  # generators whose first-order step is the Euler init
        a, b = (a - jnp.eye(size)) / spec.dt, b / spec.dt
    return a, b


def keep_constant(spec, params):
    """`params` with the lift's constant coordinate's row held: `A[c] = e_c`, `B[:, c] = 0`."""
    c = spec.lift.constant_index
    if c is None:
        return params
    a = params["A"].at[c].set(jnp.zeros_like(params["A"][c]).at[c].set(1.0))
    return params | {"A": a, "B": params["B"].at[:, c].set(0.0)}


@dataclasses.dataclass(frozen=True)
class FreeOperator(Operator):
    """Learned `A~, B~_i`; `start`: "random" (the paper's init) or "classical" (see the module);
    `learn`: "all", or "input" to hold `A~` at its start and learn only the input's `B~_i` (the
    part the study found poorly identified: the unforced motion is what the data shows best);
    `form`: "bilinear", or "linear" to let the input act through the constant coordinate only
    (EDMDc's form: the MPC's plan is then the exact solution of a QP)."""

    start: str = "random"
    learn: str = "all"
    form: str = "bilinear"

    def __post_init__(self):
        if self.start not in ("random", "classical"):
            raise ValueError(f"start={self.start!r}; allowed: ['random', 'classical']")
        if self.learn not in ("all", "input"):
            raise ValueError(f"learn={self.learn!r}; allowed: ['all', 'input']")
        if self.form not in FORMS:
            raise ValueError(f"form={self.form!r}; allowed: {list(FORMS)}")

    def for_batch(self, spec, params, encode, batch):
        return params if self.learn == "all" else params | {"A": jax.lax.stop_gradient(params["A"])}

    def check(self, spec):
        if self.start == "classical" and not (spec.lift.constant_index == 0 and getattr(spec.lift, "rank", 0)
                                              and spec.discretization == "euler"):
            raise ValueError("FreeOperator(start=classical) starts from a classical dictionary's operators: it needs a "
                             "DictionaryLift with the constant and state coordinates, and model.discretization=euler")
        if self.form == "linear" and spec.lift.constant_index is None:
            raise ValueError("FreeOperator(form=linear) lets the input act through the constant coordinate: it needs a "
                             "lift with one (DictionaryLift)")

    def init(self, spec, key_a, key_b, fitted, encoded):
        if self.start == "random":
            a, b = paper_init(spec, key_a, key_b, spec.latent_size)
            return self.project(spec, {"A": a, "B": b}, None, None)
        size, learned = spec.latent_size, spec.latent_size - spec.lift.dictionary_size()
        a = jnp.zeros((size, size))
        b = jnp.zeros((spec.input_dim, size, size))
        if fitted:
            a_c, b_c = fitted["operator"]["A"], fitted["operator"]["B"]
            p = a_c.shape[0]
            a, b = a.at[:p, :p].set(a_c), b.at[:, :p, :p].set(b_c)
        if learned:
            a_l, b_l = paper_init(spec, key_a, key_b, learned)
            a, b = a.at[-learned:, -learned:].set(a_l), b.at[:, -learned:, -learned:].set(b_l)
        return self.project(spec, {"A": a.astype(jnp.float32), "B": b.astype(jnp.float32)}, None, None)

    def project(self, spec, params, encode, batch):
        return keep_constant(spec, linear_input(spec, params) if self.form == "linear" else params)

    def frozen(self, params):
        return {"A": self.learn == "input", "B": False}


def linear_input(spec, params):
    """`params` with `B~_i` zero but for the constant's column: the input enters linearly,
    `u_i B~_i z = u_i B~_i[:, c]`, EDMDc's form."""
    c = spec.lift.constant_index
    keep = jnp.zeros(params["B"].shape[-1], params["B"].dtype).at[c].set(1.0)
    return params | {"B": params["B"] * keep}


@dataclasses.dataclass(frozen=True)
class LeastSquaresOperator(Operator):
    """`A~, B~_i` by ridge least squares (relative ridge `ridge`, see `solve.ridge_solve`) on every
    batch's encoded one-step transitions; `refit`: once more on all the training data at the end."""

    ridge: float = 1e-6
    form: str = "bilinear"
    refit: bool = True
    solves = True
    uses_data = True
    stores_fit = True

    @property
    def refits(self) -> bool:
        return self.refit

    def __post_init__(self):
        if not (isinstance(self.ridge, (int, float)) and self.ridge > 0):
            raise ValueError(f"ridge={self.ridge!r} must be > 0 (the batch's fit must be well posed)")
        if self.form not in FORMS:
            raise ValueError(f"form={self.form!r}; allowed: {list(FORMS)}")

    def check(self, spec):
        if spec.discretization != "euler":
            raise ValueError("LeastSquaresOperator fits the Euler form: model.discretization=euler")
        if self.form == "linear" and spec.lift.constant_index is None:
            raise ValueError("LeastSquaresOperator(form=linear) needs a lift with a constant coordinate")

    def fit(self, spec, z, u, z_next, weights=None):
        """`{"A", "B"}` minimising the ridge-weighted one-step error of `z (T, N)`, `u (T, m)` -> `z_next`."""
        n, m = z.shape[-1], u.shape[-1]
        if self.form == "bilinear":
            design = jnp.concatenate([z, (u[:, :, None] * z[:, None, :]).reshape(z.shape[0], m * n)], axis=1)
        else:
            design = jnp.concatenate([z, u], axis=1)
        w = ridge_solve(design, z_next, self.ridge, weights)
        a = w[:n].T
        if self.form == "bilinear":
            b = w[n:].reshape(m, n, n).transpose(0, 2, 1)
        else:
            b = jnp.zeros((m, n, n), w.dtype).at[:, :, spec.lift.constant_index].set(w[n:])
        return keep_constant(spec, {"A": a, "B": b})

    def fit_encoded(self, spec, encoded):
        z = jnp.concatenate([zs[:-1] for zs in encoded.zs])
        z_next = jnp.concatenate([zs[1:] for zs in encoded.zs])
        return self.fit(spec, z, jnp.concatenate(encoded.us), z_next)

    def init(self, spec, key_a, key_b, fitted, encoded):
        if encoded is None:
            size = spec.latent_size
            return {"A": jnp.zeros((size, size)), "B": jnp.zeros((spec.input_dim, size, size))}
        return self.fit_encoded(spec, encoded)

    def for_batch(self, spec, params, encode, batch):
        y, u, mask = batch
        steps = u.shape[1]
        z = encode(y[:, : steps + 1])  # (M, K+1, N)
        flat = lambda a: a.reshape(-1, a.shape[-1])  # noqa: E731
        weights = (mask[:, 1 : steps + 1] & mask[:, :steps]).reshape(-1).astype(z.dtype)
        fitted = self.fit(spec, flat(z[:, :-1]), flat(u), flat(z[:, 1:]), weights)
        return params | fitted

    def project(self, spec, params, encode, batch):
        """The batch's fit under the updated lift, stored (no gradient flows here), so that the
        parameters predict at every step, as a validation score reads them."""
        return jax.lax.stop_gradient(self.for_batch(spec, params, encode, batch))

    def finalize(self, spec, params, encoded):
        return params | self.fit_encoded(spec, encoded) if self.refit else params
