"""Predictors for MPC: pure functions from one measurement and a candidate input sequence to the
predicted states in the original coordinates (the metric's rotation back, `x = y @ state_basis`).

A `Predictor` is a pytree: its arrays are data, its function and static settings are metadata,
so one jitted closed loop serves every predictor of a kind. `members` stacks several predictors
(a run's model seeds) along the arrays' first axis; the closed loop runs each one.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp

from tcblran_jax import model as model_lib
from tcblran_jax import peers
from tcblran_jax.config import ConfigError
from tcblran_jax.learned import LearnedModel, ensemble_choice, ensemble_of
from tcblran_jax.pieces.lifts import monomials
from tcblran_jax.systems import ControlAffineSystem


@functools.partial(jax.tree_util.register_dataclass, data_fields=["params"],
                   meta_fields=["forward", "static", "input_dim", "members", "jacobian"])
@dataclasses.dataclass(frozen=True)
class Predictor:
    """`forward(static, params, y (n,), u (H, m)) -> x (H+1, d)`, index 0 the measured state's estimate.

    `jacobian(static, params, y, u) -> (x, dx/du (H+1, d, H, m))` where a predictor has a cheaper
    one than `jax.jacfwd` of `forward` (the default).
    """

    forward: Callable
    static: Any  # hashable settings of `forward`
    params: Any
    input_dim: int
    members: int | None = None  # params stacked over this many members, each its own predictor
    jacobian: Callable | None = None

    def states(self, y, u):
        return self.forward(self.static, self.params, y, u)

    def states_and_jacobian(self, y, u):
        """The states under `u (H, m)` and their Jacobian `(H+1, d, H, m)`."""
        if self.jacobian is not None:
            return self.jacobian(self.static, self.params, y, u)
        jac, x = jax.jacfwd(lambda v: (self.states(y, v),) * 2, has_aux=True)(u)
        return x, jac

    def member(self, i: int) -> "Predictor":
        """Member `i` of a stacked predictor."""
        return dataclasses.replace(self, params=jax.tree.map(lambda a: a[i], self.params), members=None)


# ---------------------------------------------------------------- learned models


def _learned_states(static, p, y, u):
    spec, head_spec, reencode_every = static
    y_scaled = _scaled(p, y)
    u = u.astype(jnp.float32)
    if reencode_every is not None:  # re-encoding needs the whole observation
        y_hat = model_lib.rollout(spec, p["net"], y_scaled, u, reencode_every=reencode_every)
        return ((y_hat + 1.0) * _row(p["span"]) / 2.0 + _row(p["low"])) @ p["basis"]
    z = model_lib.latent_rollout(spec, p["net"], model_lib.encode(spec, p["net"], y_scaled), u, inference=True)
    return jax.vmap(lambda zk: _head(head_spec, p, zk))(z)


def _learned_jacobian(static, p, y, u):
    """`_learned_states` and its Jacobian, chained by hand: forward mode through the latent
    recurrence (H m tangents of an N_l-vector), reverse mode through the decoder at each predicted
    latent state (d cotangents). `jax.jacfwd` of the whole would push all H m tangents through the
    decoder, several times the work (docs/control_study.md §3)."""
    spec, head_spec, _ = static
    z0 = model_lib.encode(spec, p["net"], _scaled(p, y))
    z, dz = model_lib.latent_sensitivities(spec, p["net"], z0, u.astype(jnp.float32))  # (H+1, N_l, H, m)
    head = lambda zk: _head(head_spec, p, zk)  # noqa: E731
    x = jax.vmap(head)(z)
    return x, jnp.einsum("kdl,klhm->kdhm", jax.vmap(jax.jacrev(head))(z), dz)  # dhead (H+1, d, N_l)


def _scaled(p, y):
    return (2.0 * (y - p["low"]) / p["span"] - 1.0).astype(jnp.float32)


def _head(head_spec, p, z):
    """The state `(d,)` of one latent state `z (N_l,)`: the readout with the state head folded in
    (`p["fold"]` is the identity where it could be folded, the head's matrix where it could not)."""
    return model_lib.decode(head_spec, {"decoder": p["head"]}, z) @ p["fold"] + p["offset"]


def _row(a):
    """A scaler's `low` or `span` (scalar or `(n,)`) against `(K, n)` (no implicit rank promotion)."""
    return a if jnp.ndim(a) == 0 else a[None]


def _ensemble_states(static, p, y, u):
    *one_static, kept, how = static
    return ensemble_of(jax.vmap(lambda q: _learned_states(tuple(one_static), q, y, u))(p), kept, how)


def _ensemble_jacobian(static, p, y, u):
    """The ensemble's states and Jacobian from its members': each predicted coordinate is the mean
    or median of the members' same coordinate, so its gradient weights the members' rows."""
    *one_static, kept, how = static
    xs, jacs = jax.vmap(lambda q: _learned_jacobian(tuple(one_static), q, y, u))(p)
    weights = jax.grad(lambda a: jnp.sum(ensemble_of(a, kept, how)))(xs)  # (S, H+1, d)
    return ensemble_of(xs, kept, how), jnp.einsum("skd,skdhm->kdhm", weights, jacs)


def _state_head(spec, net, low, span, basis):
    """The readout with unscaling and the rotation back folded into it (`Readout.fold`): it outputs
    the states `d` directly instead of the `n` observations (`(y + 1) span/2 + low` is affine in `y`).
    Returns the head's spec, its parameters, the matrix applied after it (the identity where the
    readout folded it in) and the offset."""
    n = basis.shape[0]
    matrix = jnp.broadcast_to(span, (n,))[:, None] / 2.0 * basis  # (n, d)
    offset = jnp.broadcast_to(span / 2.0 + low, (n,)) @ basis
    folded = spec.readout.fold(spec, net["decoder"], matrix)
    if folded is None:
        return spec, net["decoder"], matrix.astype(jnp.float32), offset
    head_spec, head = folded
    return head_spec, head, jnp.eye(basis.shape[1], dtype=jnp.float32), offset


def learned_predictor(model: LearnedModel, state_basis, ensemble: str | None = None) -> Predictor:
    """A trained run's predictor: each seed its own member (`ensemble=None`), or one predictor that
    is the seeds' "mean" or "median" prediction (over the seeds that did not diverge)."""
    how = ensemble_choice(ensemble)
    basis = jnp.asarray(state_basis)
    _check_basis(basis, model.obs_dim)
    S, low, span = model.num_seeds, jnp.asarray(model.low), jnp.asarray(model.span)
    head_spec = _state_head(model.spec, jax.tree.map(lambda a: a[0], model.params), low, span, basis)[0]
    head, fold, offset = jax.vmap(lambda net: _state_head(model.spec, net, low, span, basis)[1:])(model.params)
    p = {"net": model.params, "head": head, "fold": fold, "offset": offset,
         **{k: jnp.broadcast_to(v, (S, *v.shape)) for k, v in (("low", low), ("span", span), ("basis", basis))}}
    static = (model.spec, head_spec, model.reencode_every)
    chained = model.reencode_every is None  # re-encoding breaks the latent chain: jax.jacfwd then
    if how is not None:
        return Predictor(_ensemble_states, (*static, model.kept, how), p, model.input_dim,
                         jacobian=_ensemble_jacobian if chained else None)
    return Predictor(_learned_states, static, p, model.input_dim, members=S,
                     jacobian=_learned_jacobian if chained else None)


# ---------------------------------------------------------------- the classical peers


def _edmd_states(static, p, y, u):
    degree, rank, bilinear, relift = static
    z0 = (y - p["mean"]) @ p["pca"] / p["scale"]

    def step(psi, u_k):
        nxt = p["A"] @ psi + (jnp.einsum("m,mjq,q->j", u_k, p["B"], psi) if bilinear else p["B"] @ u_k)
        z = nxt[1 : 1 + rank]
        return (monomials(z, degree) if relift else nxt), z

    _, zs = jax.lax.scan(step, monomials(z0, degree), u)  # the dictionary of `peers.monomial_dictionary`
    z_all = jnp.concatenate([z0[None], zs])
    return (p["mean"][None] + (z_all @ p["pca"].T) * p["scale"]) @ p["basis"]


def _dmdc_states(static, p, y, u):
    del static

    def step(z, u_k):
        z = p["A"] @ z + p["B"] @ u_k
        return z, z

    z0 = y @ p["pca"]
    _, zs = jax.lax.scan(step, z0, u)
    return (jnp.concatenate([z0[None], zs]) @ p["pca"].T) @ p["basis"]


def peer_predictor(model: peers.Model, state_basis) -> Predictor:
    """A fitted classical peer (DMDc, EDMDc, bilinear EDMD, re-lifting or not) as a predictor."""
    basis = jnp.asarray(state_basis)
    _check_basis(basis, model.n_channels)
    if isinstance(model, peers.EDMDcModel):  # bilinear EDMD is a subclass
        p = {"mean": model.mean, "pca": model.basis, "scale": model.scale, "A": model.A, "B": model.B, "basis": basis}
        static = (model.degree, model.rank, isinstance(model, peers.BilinearEDMDModel), model.relift)
        return Predictor(_edmd_states, static, jax.tree.map(jnp.asarray, p), model.n_inputs)
    if isinstance(model, peers.DMDcModel):
        p = {"pca": model.basis, "A": model.A, "B": model.B, "basis": basis}
        return Predictor(_dmdc_states, (), jax.tree.map(jnp.asarray, p), model.n_inputs)
    raise ConfigError(f"{type(model).__name__} cannot be controlled: its prediction ignores the input")


# ---------------------------------------------------------------- the true system


def _rk4(system: ControlAffineSystem, x, u_k, dt: float, substeps: int):
    h = dt / substeps

    def sub(_, x):
        k1 = system.vector_field(x, u_k)
        k2 = system.vector_field(x + 0.5 * h * k1, u_k)
        k3 = system.vector_field(x + 0.5 * h * k2, u_k)
        k4 = system.vector_field(x + h * k3, u_k)
        return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    return jax.lax.fori_loop(0, substeps, sub, x)


def _oracle_states(static, p, y, u):
    system, dt, substeps = static
    x0 = y @ p["basis"]

    def step(x, u_k):
        x = _rk4(system, x, u_k, dt, substeps)
        return x, x

    _, xs = jax.lax.scan(step, x0, u)
    return jnp.concatenate([x0[None], xs])


def oracle_predictor(system: ControlAffineSystem, state_basis, dt: float, substeps: int = 10) -> Predictor:
    """The true dynamics as a predictor (RK4, `substeps` per interval): the upper bound of MPC."""
    basis = jnp.asarray(state_basis)
    if basis.ndim != 2 or basis.shape[1] != system.state_dim:
        raise ConfigError(f"state_basis: shape {tuple(basis.shape)}, expected (n, {system.state_dim}) for {system.name!r}")
    return Predictor(_oracle_states, (system, float(dt), int(substeps)), {"basis": basis}, system.input_dim)


def _check_basis(basis, obs_dim: int) -> None:
    if basis.ndim != 2 or basis.shape[0] != obs_dim:
        raise ConfigError(f"state_basis: shape {tuple(basis.shape)}, expected ({obs_dim}, d) for a model of {obs_dim} observations")
