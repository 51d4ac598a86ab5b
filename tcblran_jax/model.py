"""The bilinear Koopman model: a lift, a bilinear latent recurrence and a readout, as pure functions.

The pieces are the spec's (`tcblran_jax.pieces`): what the latent contains (`spec.lift`), how it is
read out (`spec.readout`) and how its operators are obtained (`spec.operator`); BLRAN / tcBLRAN's
are the defaults, the paper's MLP encoder and decoder around free `A~, B~_i`. Parameters are a plain
pytree `{"encoder": the lift's, "decoder": the readout's, "A", "B"}`, so the training core jits and
vmaps plain arrays.
"""

from __future__ import annotations

import dataclasses
import functools
import enum
import math
import numbers
from typing import Any

import jax
import jax.numpy as jnp

from tcblran_jax import pieces

Params = dict[str, Any]


class Discretization(enum.StrEnum):
    """The latent step: `euler` z' = (A + sum B_i u_i) z (the paper); `expm` z' = expm((A + sum B_i u_i) dt) z."""

    euler = "euler"
    expm = "expm"


_LEAST = {"obs_dim": 1, "input_dim": 1, "latent_dim": 1, "hidden": 1, "depth": 0}  # ModelSpec's sizes, their least
PIECES = {"lift": pieces.Lift, "readout": pieces.Readout, "operator": pieces.Operator}  # ModelSpec's pieces, their kinds


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """The static shape of a model: everything but its parameters (hashable, a jit static).

    `latent_dim` is the number of learned latent features; `latent_size` the latent's full size
    (the lift's: a dictionary lift adds its classical coordinates).
    """

    obs_dim: int
    input_dim: int
    latent_dim: int = 12
    hidden: int = 128
    depth: int = 2
    discretization: Discretization = Discretization.euler
    dt: float = 0.1
    a_scale: float = 0.99
    b_init_std: float = 0.01
    lift: pieces.Lift = pieces.DEFAULTS["lift"]
    readout: pieces.Readout = pieces.DEFAULTS["readout"]
    operator: pieces.Operator = pieces.DEFAULTS["operator"]

    def __post_init__(self):
        _check_numbers(self)
        if self.discretization not in tuple(Discretization):
            raise ValueError(f"discretization={self.discretization!r}; allowed: {[d.value for d in Discretization]}")
        object.__setattr__(self, "discretization", Discretization(self.discretization))
        for name, kind in PIECES.items():
            if not isinstance(getattr(self, name), kind):
                raise ValueError(f"{name}={getattr(self, name)!r} is not a {kind.__name__}")

    @property
    def latent_size(self) -> int:
        return self.lift.size(self)

    @property
    def uses_data(self) -> bool:
        """Whether initialising the parameters reads the training data (a least-squares start)."""
        return any(getattr(getattr(self, name), "uses_data", False) for name in PIECES)


def _check_numbers(spec: ModelSpec) -> None:
    """Refuse (a one-line `ValueError`) sizes that are not ints of at least `_LEAST`, and a `dt`,
    `a_scale` or `b_init_std` that is not a finite number (`dt` > 0); store them as int and float."""
    for name, least in _LEAST.items():
        value = getattr(spec, name)
        if not (isinstance(value, numbers.Integral) and not isinstance(value, bool) and value >= least):
            raise ValueError(f"{name}={value!r} must be an int >= {least}")
        object.__setattr__(spec, name, int(value))
    for name in ("dt", "a_scale", "b_init_std"):
        value = getattr(spec, name)
        if not (isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)):
            raise ValueError(f"{name}={value!r} must be a finite number")
        object.__setattr__(spec, name, float(value))
    if spec.dt <= 0:
        raise ValueError(f"dt={spec.dt!r} must be > 0")


def spec_record(spec: ModelSpec) -> dict:
    """The spec as plain values: its fields, each piece as a config node (`pieces.record`)."""
    record = {}
    for f in dataclasses.fields(spec):
        value = getattr(spec, f.name)
        record[f.name] = pieces.record(value) if f.name in PIECES else (str(value) if isinstance(value, enum.Enum) else value)
    return record


def spec_from_record(record: dict, trusted: bool | tuple = ()) -> ModelSpec:
    """The spec of `spec_record`; a record from before the pieces existed has the paper's. `trusted`
    as in `pieces.build`. A missing or invalid field is a `KeyError`, `TypeError` or `ValueError`."""
    values = {}
    for f in dataclasses.fields(ModelSpec):
        if f.name in PIECES:
            node = record.get(f.name, pieces.record(pieces.DEFAULTS[f.name]))
            values[f.name] = pieces.build(node, PIECES[f.name], f"model.{f.name}", trusted)
        elif f.name in record or f.default is dataclasses.MISSING:
            values[f.name] = record[f.name]
    return ModelSpec(**values)


def fit_pieces(spec: ModelSpec, data: pieces.FitData) -> tuple[ModelSpec, dict]:
    """The spec with its lift's options resolved on the training `data` (on the host, in NumPy: a
    cross-validated dictionary), and what its pieces' `init` needs of that fit (arrays)."""
    lift, fitted = spec.lift.fit(spec, data)
    spec = dataclasses.replace(spec, lift=lift)
    check_pieces(spec)
    return spec, fitted


def fits_data(spec: ModelSpec) -> bool:
    """Whether `fit_pieces` reads the data: a lift with a `fit` of its own (the spec may come from it)."""
    return type(spec.lift).fit is not pieces.Lift.fit


def check_pieces(spec: ModelSpec) -> None:
    """Refuse (a one-line `ValueError`) pieces that do not go together (e.g. a classical start
    without a classical dictionary)."""
    for name in PIECES:
        getattr(spec, name).check(spec)


def init_params(spec: ModelSpec, key: jax.Array, data=None, fitted: dict | None = None) -> Params:
    """The pieces' initial parameters (the paper's: encoder and decoder in PyTorch's default init,
    A~ = a_scale x polar factor of N(0, 1/N_l), B~ small). `fitted` is `fit_pieces`' (None: shapes
    only), `data` the scaled training trajectories `(ys, us)` for the pieces that start from a fit."""
    k_enc, k_dec, k_a, k_b = jax.random.split(key, 4)
    lift = spec.lift.init(spec, k_enc, fitted)
    encoded = None if data is None else pieces.Encoded(
        tuple(spec.lift(spec, lift, y) for y in data[0]), tuple(data[0]), tuple(data[1]))
    return {"encoder": lift, "decoder": spec.readout.init(spec, k_dec, fitted, encoded),
            **spec.operator.init(spec, k_a, k_b, fitted, encoded)}


def encode(spec: ModelSpec, params: Params, y: jax.Array) -> jax.Array:
    """`(..., n) -> (..., N)`: the lift."""
    return spec.lift(spec, params["encoder"], y)


def decode(spec: ModelSpec, params: Params, z: jax.Array) -> jax.Array:
    """`(..., N) -> (..., n)`: the readout."""
    return spec.readout(spec, params["decoder"], z)


def step_matrix(spec: ModelSpec, params: Params, u: jax.Array) -> jax.Array:
    """The latent transition matrix for input `u (..., m)`: `(..., N_l, N_l)`."""
    a = jnp.expand_dims(params["A"], tuple(range(u.ndim - 1)))
    generator = a + jnp.einsum("...m,mij->...ij", u, params["B"])
    if spec.discretization == "euler":
        return generator
    return jax.vmap(jax.scipy.linalg.expm)(
        (generator * spec.dt).reshape(-1, spec.latent_size, spec.latent_size)
    ).reshape(generator.shape)


def latent_step(spec: ModelSpec, params: Params, z: jax.Array, u: jax.Array) -> jax.Array:
    """One bilinear step `z (..., N_l)`, `u (..., m)` -> `z' (..., N_l)`."""
    return _stepper(spec, params)(z, u)


def _stepper(spec: ModelSpec, params: Params, inference: bool = False):
    """`latent_step` as a function of `(z, u)`, with what does not depend on them formed once: a
    scan over this closure keeps the stacked operators out of its loop (XLA re-formed them on every
    step otherwise: an MPC plan's predicted states took 6x as long on CPU).

    `inference=True` (nothing differentiates it with respect to the parameters) lays the stack out
    as the CPU's matmul wants it, `[A^T, B_1^T, ...] (N_l, (1+m) N_l)`: the same values, bit for
    bit, where XLA otherwise transposed a parameter stack on every step (an MPC plan 1.8x slower).
    Training keeps the einsum: its gradient with respect to the stack rounds differently in the
    other layout, and the golden test pins the paper's training to the bit."""
    if spec.discretization != "euler":
        return lambda z, u: jnp.einsum("...ij,...j->...i", step_matrix(spec, params, u), z)
    # z A^T + sum_i u_i z B_i^T, as one matmul against the stacked [A; B_1; ...; B_m].
    ab = jnp.concatenate([params["A"][None], params["B"]], axis=0)  # (1+m, N_l, N_l)
    if inference:
        ab_t = jnp.moveaxis(ab, -1, 0).reshape(ab.shape[-1], -1)
        stacked = lambda z: (z @ ab_t).reshape(*z.shape[:-1], *ab.shape[:2])  # noqa: E731
    else:
        stacked = lambda z: jnp.einsum("...j,cij->...ci", z, ab)  # noqa: E731

    def step(z, u):
        coeff = jnp.concatenate([jnp.ones(u.shape[:-1] + (1,), u.dtype), u], axis=-1)
        return jnp.einsum("...c,...ci->...i", coeff, stacked(z))

    return step


def latent_rollout(spec: ModelSpec, params: Params, z0: jax.Array, u: jax.Array, *,
                   inference: bool = False) -> jax.Array:
    """`z0 (..., N_l)` under `u (..., K, m)` -> `(..., K+1, N_l)` with index 0 = `z0` (a `lax.scan`).
    `inference=True`: the same values, faster where nothing differentiates the parameters (`_stepper`)."""
    u_steps = jnp.moveaxis(u, -2, 0)
    step = _stepper(spec, params, inference)

    def body(z, u_k):
        z_next = step(z, u_k)
        return z_next, z_next

    _, zs = jax.lax.scan(body, z0, u_steps)
    return jnp.concatenate([z0[..., None, :], jnp.moveaxis(zs, 0, -2)], axis=-2)


def latent_sensitivities(spec: ModelSpec, params: Params, z0: jax.Array, u: jax.Array) -> tuple[jax.Array, jax.Array]:
    """One latent rollout `z0 (N_l,)` under `u (K, m)` and its input sensitivities: `(z (K+1, N_l),
    dz/du (K+1, N_l, K, m))`; the states are `latent_rollout(..., inference=True)`'s, bit for bit.

    Euler steps (`z' = M(u) z`, `M(u) = A~ + sum_i u_i B~_i`) write the forward sensitivity
    recursion out, where `jax.jacfwd` of `latent_rollout` would do: `T_{k+1} = M(u_k) T_k +
    (B~ z_k) e_k^T` multiplies the K m tangents by one `N_l x N_l` matrix per step; forward mode
    through the stacked step multiplies them by `[A~; B~_i]`, (1+m) times the work. Other
    discretisations (`expm`) take `jax.jacfwd`."""
    if spec.discretization != "euler":
        rollout = lambda v: latent_rollout(spec, params, z0, v, inference=True)  # noqa: E731
        dz, z = jax.jacfwd(lambda v: (rollout(v),) * 2, has_aux=True)(u)
        return z, dz
    z = latent_rollout(spec, params, z0, u, inference=True)
    steps, m = u.shape
    size = z0.shape[-1]
    bz = jnp.einsum("mij,kj->kim", params["B"], z[:-1])  # (K, N_l, m): d z_{k+1} / d u_k

    def body(t, inputs):
        k, u_k, bz_k = inputs
        t_next = (step_matrix(spec, params, u_k) @ t.reshape(size, steps * m)).reshape(size, steps, m)
        t_next = t_next.at[:, k].add(bz_k)
        return t_next, t_next

    t0 = jnp.zeros((size, steps, m), z.dtype)
    _, ts = jax.lax.scan(body, t0, (jnp.arange(steps), u, bz))
    return z, jnp.concatenate([t0[None], ts])


def reencoded_rollout(spec: ModelSpec, params: Params, z0: jax.Array, u: jax.Array, every: int, *,
                      inference: bool = False) -> jax.Array:
    """Like `latent_rollout`, but the latent state is decoded and re-encoded every `every` steps."""
    u_steps = jnp.moveaxis(u, -2, 0)
    step = _stepper(spec, params, inference)

    def body(carry, u_k):
        z, k = carry
        z_next = step(z, u_k)
        z_next = jnp.where((k + 1) % every == 0, encode(spec, params, decode(spec, params, z_next)), z_next)
        return (z_next, k + 1), z_next

    _, zs = jax.lax.scan(body, (z0, jnp.zeros((), jnp.int32)), u_steps)
    return jnp.concatenate([z0[..., None, :], jnp.moveaxis(zs, 0, -2)], axis=-2)


def rollout(spec: ModelSpec, params: Params, y0: jax.Array, u: jax.Array, *,
            reencode_every: int | None = None) -> jax.Array:
    """Open-loop prediction: scaled `y0 (..., n)` under `u (..., K, m)` -> `(..., K+1, n)`.

    Index 0 is the reconstruction of `y0`. `reencode_every=r` decodes and re-encodes the latent
    state every r steps (`None`, the paper's rollout, never does). Prediction, not training (whose
    losses call `latent_rollout`): its latent steps take the inference layout (`_stepper`), the
    same values; a 250-step prediction of one state by 10 seeds took 8x as long without it.
    """
    z0 = encode(spec, params, y0)
    if reencode_every is not None:
        return decode(spec, params, reencoded_rollout(spec, params, z0, u, reencode_every, inference=True))
    return decode(spec, params, latent_rollout(spec, params, z0, u, inference=True))


def rollout_seeds(spec: ModelSpec, params: Params, y0: jax.Array, u: jax.Array, *,
                  reencode_every: int | None = None) -> jax.Array:
    """`rollout` of stacked params (leading seed axis S) from every scaled `y0 (N, n)` under its
    `u (N, K, m)`: `(S, N, K+1, n)`."""
    one = functools.partial(rollout, spec, reencode_every=reencode_every)
    per_ic = jax.vmap(one, in_axes=(None, 0, 0))
    return jax.vmap(per_ic, in_axes=(0, None, None))(params, y0, u)
