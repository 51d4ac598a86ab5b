"""Closed loops on the true plant: measure, plan, apply the first input for dt, repeat.

The plant is the diffrax simulator of the true system under piecewise-constant input, seen only
through its lifted measurement `y = x @ state_basis.T` (plus Gaussian noise of `noise_std`). The
whole loop is one jitted program, vmapped over initial conditions and the predictor's members,
and runs in float64 (the learned models compute in float32 inside it, as trained).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tcblran_jax import limits
from tcblran_jax import systems as systems_lib
from tcblran_jax.config import ConfigError
from tcblran_jax.control.controller import FunctionPlant, function_loop
from tcblran_jax.control.mpc import MPC
from tcblran_jax.control.predictors import Predictor
from tcblran_jax.control.step import initial_memory, mpc_step
from tcblran_jax.data import DataError


@dataclasses.dataclass(frozen=True)
class Plant:
    """The true system, its measurement `y = x @ state_basis.T` and the control interval `dt`."""

    system: systems_lib.ControlAffineSystem
    state_basis: np.ndarray  # (n, d), orthonormal columns
    dt: float
    noise_std: float = 0.0  # of the measurement, per channel
    rtol: float = 1e-9
    atol: float = 1e-11


class ClosedLoop(NamedTuple):
    """States `x (..., N, K+1, d)`, applied inputs `u (..., N, K, m)` and the solver's inner
    iterations per control step `(..., N, K)`; `...` is the predictor's members, if any."""

    x: np.ndarray
    u: np.ndarray
    iterations: np.ndarray


def closed_loop(mpc: MPC, predictor: Predictor, plant, x0, reference, *, seed: int = 0) -> ClosedLoop:
    """Run MPC from each initial state `x0 (N, d)` along `reference (N, K+1, d)` for K steps.

    `plant`: a `Plant` (a `ControlAffineSystem`, simulated with diffrax inside one jitted program),
    or a plant of your own, a function `x_next = f(x, u)` over one interval (or a `FunctionPlant`,
    to say how it is measured), run one Python step at a time with a `Controller`.
    """
    if not isinstance(plant, Plant):
        plant = plant if isinstance(plant, FunctionPlant) else FunctionPlant(plant)
        if not callable(plant.step):
            raise ConfigError(f"plant: {plant.step!r} is neither a Plant nor a function x_next = f(x, u)")
        x0, reference = check_references(np.asarray(x0).shape[-1], x0, reference)
        return ClosedLoop(*function_loop(mpc, predictor, plant, x0, reference))
    x0, reference = check_loop(predictor, plant, x0, reference)
    check_loop_memory(mpc, predictor, x0.shape[0], reference.shape[1] - 1, plant.system.state_dim)
    keys = jax.random.split(jax.random.key(seed), x0.shape[0])
    with jax.enable_x64(True):
        out = _run(mpc, plant.system, float(plant.dt), plant.rtol, plant.atol, predictor,
                   jnp.asarray(plant.state_basis, jnp.float64), jnp.float64(plant.noise_std), jnp.asarray(x0),
                   jnp.asarray(reference), keys)
        return ClosedLoop(*(np.asarray(a) for a in out))



def free_response(plant: Plant, x0, num_steps: int) -> np.ndarray:
    """The plant without control (u = 0): states `(N, K+1, d)`."""
    x0 = np.asarray(x0, np.float64)
    u = np.zeros((x0.shape[0], num_steps, plant.system.input_dim))
    return systems_lib.simulate(plant.system, x0, u, plant.dt, rtol=plant.rtol, atol=plant.atol)


@functools.partial(jax.jit, static_argnames=("mpc", "system", "dt", "rtol", "atol"))
def _run(mpc, system, dt, rtol, atol, predictor, basis, noise_std, x0, reference, keys):
    def one(pred, x0, ref, key):
        return _one_loop(mpc, system, dt, rtol, atol, pred, basis, noise_std, x0, ref, key)

    per_ic = jax.vmap(one, in_axes=(None, 0, 0, 0))
    if predictor.members is None:
        return per_ic(predictor, x0, reference, keys)
    return jax.vmap(lambda p: per_ic(dataclasses.replace(predictor, params=p, members=None), x0, reference, keys))(
        predictor.params)


def _one_loop(mpc, system, dt, rtol, atol, predictor, basis, noise_std, x0, ref, key):
    H, m, num_steps = mpc.horizon, predictor.input_dim, ref.shape[0] - 1
    padded = jnp.concatenate([ref, jnp.repeat(ref[-1:], H, axis=0)])  # past the end: not scored

    def control_step(carry, k):
        x, memory = carry
        noise = noise_std * jax.random.normal(jax.random.fold_in(key, k), (basis.shape[0],), jnp.float64)
        y = x @ basis.T + noise
        target = jax.lax.dynamic_slice_in_dim(padded, k + 1, H)
        scored = (k + 1 + jnp.arange(H) <= num_steps).astype(jnp.float64)  # the horizon shrinks at the end
        u_plan, iterations, memory = mpc_step(mpc, predictor, y, y @ basis, target, scored, memory, k == 0)
        x_next = systems_lib.interval_step(system, x, u_plan[0], dt, rtol=rtol, atol=atol)
        return (x_next, memory), (x_next, u_plan[0], iterations)

    start = (x0, initial_memory(H, m, x0.shape[0]))
    _, (xs, us, iterations) = jax.lax.scan(control_step, start, jnp.arange(num_steps))
    return jnp.concatenate([x0[None], xs]), us, iterations


def check_loop(predictor: Predictor, plant: Plant, x0, reference):
    """Refuse a loop whose pieces do not fit (a one-line error naming the piece)."""
    x0, reference = np.asarray(x0, np.float64), np.asarray(reference, np.float64)
    d, m = plant.system.state_dim, plant.system.input_dim
    if predictor.input_dim != m:
        raise ConfigError(f"the model has {predictor.input_dim} inputs, the plant {plant.system.name!r} has {m}")
    if np.shape(plant.state_basis)[1:] != (d,):
        raise ConfigError(f"state_basis: shape {np.shape(plant.state_basis)}, expected (n, {d})")
    x0, reference = check_references(d, x0, reference)
    if not (np.isfinite(plant.noise_std) and plant.noise_std >= 0):
        raise ConfigError(f"noise_std={plant.noise_std!r} must be finite and >= 0")
    return x0, reference


def check_references(d: int, x0, reference):
    """Initial states `(N, d)` and references `(N, K+1, d)`, K >= 1, finite (one-line errors)."""
    x0, reference = np.asarray(x0, np.float64), np.asarray(reference, np.float64)
    if x0.ndim != 2 or x0.shape[1] != d:
        raise DataError(f"x0: shape {x0.shape}, expected (N, {d})")
    if reference.ndim != 3 or reference.shape[0] != x0.shape[0] or reference.shape[2] != d:
        raise DataError(f"reference: shape {reference.shape}, expected (N={x0.shape[0]}, K+1, d={d})")
    if reference.shape[1] < 2:
        raise DataError(f"reference: {reference.shape[1]} states, expected K+1 >= 2 (one control step at least)")
    for name, a in (("x0", x0), ("reference", reference)):
        if not np.all(np.isfinite(a)):
            raise DataError(f"{name} is not finite")
    return x0, reference


def check_loop_memory(mpc: MPC, predictor: Predictor, num_ics: int, num_steps: int, state_dim: int) -> None:
    """Refuse (a one-line `ConfigError`) a batch of loops, initial states x the predictor's members,
    all solved at once, whose QPs cannot fit the memory budget (`limits.mpc_loop_bytes`)."""
    members = predictor.members or 1
    part = limits.Part(f"{num_ics} initial states x {members} members of control.horizon={mpc.horizon} QPs "
                       f"({predictor.input_dim} inputs, {num_steps} steps)",
                       limits.mpc_loop_bytes(num_ics * members, mpc.horizon, predictor.input_dim, state_dim, num_steps),
                       "lower control.horizon, or run fewer initial states or members at a time")
    limits.check_memory([part], "this closed loop", ConfigError)
