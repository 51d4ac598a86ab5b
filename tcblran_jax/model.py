"""BLRAN / tcBLRAN: MLP encoder and decoder around a bilinear latent recurrence, as pure functions.

Parameters are a plain pytree `{"encoder", "decoder", "A", "B"}`; Flax Linen defines the layers
and is only ever called through `apply`, so the training core jits and vmaps plain arrays.
"""

from __future__ import annotations

import dataclasses
import functools
import enum
import math
import numbers
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

Params = dict[str, Any]


def _torch_uniform(fan_in: int):
    """PyTorch's default `nn.Linear` init, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), for kernel and bias."""
    bound = 1.0 / math.sqrt(fan_in)
    return lambda key, shape, dtype=jnp.float32: jax.random.uniform(key, shape, dtype, -bound, bound)


class MLP(nn.Module):
    """`in -> hidden (tanh) x depth -> out (linear)`."""

    in_dim: int
    hidden: int
    depth: int
    out_dim: int

    @nn.compact
    def __call__(self, x):
        widths = [self.hidden] * self.depth + [self.out_dim]
        fan_in = self.in_dim
        for i, width in enumerate(widths):
            init = _torch_uniform(fan_in)
            x = nn.Dense(width, kernel_init=init, bias_init=init, name=f"dense{i}")(x)
            if i < self.depth:
                x = jnp.tanh(x)
            fan_in = width
        return x


class Discretization(enum.StrEnum):
    """The latent step: `euler` z' = (A + sum B_i u_i) z (the paper); `expm` z' = expm((A + sum B_i u_i) dt) z."""

    euler = "euler"
    expm = "expm"


_LEAST = {"obs_dim": 1, "input_dim": 1, "latent_dim": 1, "hidden": 1, "depth": 0}  # ModelSpec's sizes, their least


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """The static shape of a model: everything but its parameters (hashable, a jit static)."""

    obs_dim: int
    input_dim: int
    latent_dim: int = 12
    hidden: int = 128
    depth: int = 2
    discretization: Discretization = Discretization.euler
    dt: float = 0.1
    a_scale: float = 0.99
    b_init_std: float = 0.01

    def __post_init__(self):
        _check_numbers(self)
        if self.discretization not in tuple(Discretization):
            raise ValueError(f"discretization={self.discretization!r}; allowed: {[d.value for d in Discretization]}")
        object.__setattr__(self, "discretization", Discretization(self.discretization))

    @property
    def encoder(self) -> MLP:
        return MLP(self.obs_dim, self.hidden, self.depth, self.latent_dim)

    @property
    def decoder(self) -> MLP:
        return MLP(self.latent_dim, self.hidden, self.depth, self.obs_dim)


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


def init_params(spec: ModelSpec, key: jax.Array) -> Params:
    """Encoder/decoder in PyTorch's default init; A~ = a_scale x polar factor of N(0, 1/N_l); B~ small."""
    k_enc, k_dec, k_a, k_b = jax.random.split(key, 4)
    n_l = spec.latent_dim
    g = jax.random.normal(k_a, (n_l, n_l)) / jnp.sqrt(n_l)
    u_, _, vt = jnp.linalg.svd(g)
    a = spec.a_scale * (u_ @ vt)
    b = spec.b_init_std * jax.random.normal(k_b, (spec.input_dim, n_l, n_l))
    if spec.discretization == "expm":  # generators whose first-order step is the Euler init
        a, b = (a - jnp.eye(n_l)) / spec.dt, b / spec.dt
    return {
        "encoder": spec.encoder.init(k_enc, jnp.zeros((spec.obs_dim,)))["params"],
        "decoder": spec.decoder.init(k_dec, jnp.zeros((n_l,)))["params"],
        "A": a,
        "B": b,
    }


def encode(spec: ModelSpec, params: Params, y: jax.Array) -> jax.Array:
    """`(..., n) -> (..., N_l)`."""
    return spec.encoder.apply({"params": params["encoder"]}, y)


def decode(spec: ModelSpec, params: Params, z: jax.Array) -> jax.Array:
    """`(..., N_l) -> (..., n)`."""
    return spec.decoder.apply({"params": params["decoder"]}, z)


def step_matrix(spec: ModelSpec, params: Params, u: jax.Array) -> jax.Array:
    """The latent transition matrix for input `u (..., m)`: `(..., N_l, N_l)`."""
    a = jnp.expand_dims(params["A"], tuple(range(u.ndim - 1)))
    generator = a + jnp.einsum("...m,mij->...ij", u, params["B"])
    if spec.discretization == "euler":
        return generator
    return jax.vmap(jax.scipy.linalg.expm)(
        (generator * spec.dt).reshape(-1, spec.latent_dim, spec.latent_dim)
    ).reshape(generator.shape)


def latent_step(spec: ModelSpec, params: Params, z: jax.Array, u: jax.Array) -> jax.Array:
    """One bilinear step `z (..., N_l)`, `u (..., m)` -> `z' (..., N_l)`."""
    if spec.discretization == "euler":
        # z A^T + sum_i u_i z B_i^T, as one matmul against the stacked [A; B_1; ...; B_m].
        ab = jnp.concatenate([params["A"][None], params["B"]], axis=0)  # (1+m, N_l, N_l)
        zz = jnp.einsum("...j,cij->...ci", z, ab)
        coeff = jnp.concatenate([jnp.ones(u.shape[:-1] + (1,), u.dtype), u], axis=-1)
        return jnp.einsum("...c,...ci->...i", coeff, zz)
    return jnp.einsum("...ij,...j->...i", step_matrix(spec, params, u), z)


def latent_rollout(spec: ModelSpec, params: Params, z0: jax.Array, u: jax.Array) -> jax.Array:
    """`z0 (..., N_l)` under `u (..., K, m)` -> `(..., K+1, N_l)` with index 0 = `z0` (a `lax.scan`)."""
    u_steps = jnp.moveaxis(u, -2, 0)

    def body(z, u_k):
        z_next = latent_step(spec, params, z, u_k)
        return z_next, z_next

    _, zs = jax.lax.scan(body, z0, u_steps)
    return jnp.concatenate([z0[..., None, :], jnp.moveaxis(zs, 0, -2)], axis=-2)


def reencoded_rollout(spec: ModelSpec, params: Params, z0: jax.Array, u: jax.Array, every: int) -> jax.Array:
    """Like `latent_rollout`, but the latent state is decoded and re-encoded every `every` steps."""
    u_steps = jnp.moveaxis(u, -2, 0)

    def body(carry, u_k):
        z, k = carry
        z_next = latent_step(spec, params, z, u_k)
        z_next = jnp.where((k + 1) % every == 0, encode(spec, params, decode(spec, params, z_next)), z_next)
        return (z_next, k + 1), z_next

    _, zs = jax.lax.scan(body, (z0, jnp.zeros((), jnp.int32)), u_steps)
    return jnp.concatenate([z0[..., None, :], jnp.moveaxis(zs, 0, -2)], axis=-2)


def rollout(spec: ModelSpec, params: Params, y0: jax.Array, u: jax.Array, *,
            reencode_every: int | None = None) -> jax.Array:
    """Open-loop prediction: scaled `y0 (..., n)` under `u (..., K, m)` -> `(..., K+1, n)`.

    Index 0 is the reconstruction of `y0`. `reencode_every=r` decodes and re-encodes the latent
    state every r steps (`None`, the paper's rollout, never does).
    """
    z0 = encode(spec, params, y0)
    if reencode_every is not None:
        return decode(spec, params, reencoded_rollout(spec, params, z0, u, reencode_every))
    return decode(spec, params, latent_rollout(spec, params, z0, u))


def rollout_seeds(spec: ModelSpec, params: Params, y0: jax.Array, u: jax.Array, *,
                  reencode_every: int | None = None) -> jax.Array:
    """`rollout` of stacked params (leading seed axis S) from every scaled `y0 (N, n)` under its
    `u (N, K, m)`: `(S, N, K+1, n)`."""
    one = functools.partial(rollout, spec, reencode_every=reencode_every)
    per_ic = jax.vmap(one, in_axes=(None, 0, 0))
    return jax.vmap(per_ic, in_axes=(0, None, None))(params, y0, u)
