"""Control-affine systems, piecewise-constant controls and their diffrax simulation."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from tcblran_jax.choices import Signal

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class ControlAffineSystem:
    """`x' = f(x, p) + g(x, p) @ u` with `g(x, p)` of shape `(state_dim, input_dim)`."""

    name: str
    drift: Callable[[Array, Mapping[str, float]], Array]
    input_matrix: Callable[[Array, Mapping[str, float]], Array]
    params: tuple[tuple[str, float], ...]
    state_dim: int
    input_dim: int

    def __post_init__(self):
        if isinstance(self.params, Mapping):  # frozen and hashable, so a system can be a jit static
            object.__setattr__(self, "params", tuple(sorted((k, float(v)) for k, v in self.params.items())))

    def vector_field(self, x: Array, u: Array) -> Array:
        p = dict(self.params)
        return self.drift(x, p) + self.input_matrix(x, p) @ u


def _second_order_input(x, p):
    del p
    return jnp.array([[0.0], [1.0]], dtype=x.dtype)


def _pendulum_drift(x, p):
    return jnp.stack([x[1], -(p["g"] / p["l"]) * jnp.sin(x[0])])


def _vdp_drift(x, p):
    return jnp.stack([x[1], p["mu"] * (1.0 - x[0] ** 2) * x[1] - x[0]])


def _duffing_drift(x, p):
    return jnp.stack([x[1], -p["delta"] * x[1] - p["alpha"] * x[0] - p["beta"] * x[0] ** 3])


def pendulum(g: float = 9.8, l: float = 1.0) -> ControlAffineSystem:
    """theta'' + (g/l) sin(theta) = u."""
    return ControlAffineSystem("pendulum", _pendulum_drift, _second_order_input, {"g": g, "l": l}, 2, 1)


def vdp(mu: float = 1.0) -> ControlAffineSystem:
    """x'' = mu (1 - x^2) x' - x + u."""
    return ControlAffineSystem("vdp", _vdp_drift, _second_order_input, {"mu": mu}, 2, 1)


def duffing(alpha: float = -1.0, beta: float = 1.0, delta: float = 0.02) -> ControlAffineSystem:
    """x'' = -delta x' - alpha x - beta x^3 + u."""
    params = {"alpha": alpha, "beta": beta, "delta": delta}
    return ControlAffineSystem("duffing", _duffing_drift, _second_order_input, params, 2, 1)


SYSTEMS: dict[str, Callable[..., ControlAffineSystem]] = {
    "pendulum": pendulum,
    "vdp": vdp,
    "duffing": duffing,
}


def _instantiate(target: str, params: dict):
    """`hydra.utils.instantiate({"_target_": target, **params})` with `_recursive_=False`: import
    `target` and call it with the plain `params` (nothing nested in them is built); its failure is
    one `ValueError` line that keeps the cause."""
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    try:
        return instantiate({"_target_": target, **params}, _recursive_=False, _convert_="all")
    except InstantiationException as err:
        cause = err.__cause__ or err
        what = "cannot be imported" if isinstance(cause, (ImportError, AttributeError)) or "Error locating target" in str(err) else "failed"
        raise ValueError(f"system._target_={target!r} {what} with system.params={params}: "
                         f"{type(cause).__name__}: {_one_line(cause)}") from None
    except Exception as err:  # the user's code: its failure, in one line
        raise ValueError(f"system._target_={target!r} failed with system.params={params}: {type(err).__name__}: "
                         f"{_one_line(err)}") from None


def _one_line(err: BaseException) -> str:
    return "; ".join(line.strip() for line in str(err).splitlines() if line.strip())


HYDRA_KEYS = ("_target_", "_args_", "_partial_", "_recursive_", "_convert_")  # what instantiate reads as instructions


def check_plain(params, where: str = "system.params") -> None:
    """Refuse parameters that are not plain data: a key Hydra's `instantiate` reads as an instruction
    (a nested `_target_` would import and call what it names), at any depth, or a value that is not
    a number, string, bool, None, list or mapping. A recorded config is data, never code."""
    if isinstance(params, Mapping):
        for key, value in params.items():
            if key in HYDRA_KEYS:
                raise ValueError(f"{where}.{key}: parameters are plain values; {key} is an instruction to Hydra "
                                 "(it would import or call code) and is not allowed here")
            check_plain(value, f"{where}.{key}")
    elif isinstance(params, (list, tuple)):
        for i, value in enumerate(params):
            check_plain(value, f"{where}.{i}")
    elif not (params is None or isinstance(params, (bool, int, float, str))):
        raise ValueError(f"{where}: {type(params).__name__} is not a plain value")


def make_system(name: str, params: Mapping[str, Any] | None = None, target: str | None = None) -> ControlAffineSystem:
    """A built-in system by name, or a user's from `target` ("module.attr" returning a system);
    `params` must be plain data (`check_plain`)."""
    params = dict(params or {})
    check_plain(params)
    if target:
        system = _instantiate(target, params)
        if not isinstance(system, ControlAffineSystem):
            raise ValueError(f"system._target_={target!r} returned {type(system).__name__}, not ControlAffineSystem")
        return system
    if name not in SYSTEMS:
        raise ValueError(f"unknown system {name!r}; choose one of {sorted(SYSTEMS)} or give system._target_")
    try:
        return SYSTEMS[name](**params)
    except TypeError as err:
        raise ValueError(f"bad parameters for system {name!r}: {err}") from None


SIGNALS = tuple(Signal)
MULTISINE_COMPONENTS = 8  # sinusoids per input channel


def random_control(key: Array, num_steps: int, input_dim: int, *, u_max: float, hold: int = 1,
                   signal: str = "uniform") -> Array:
    """Piecewise-constant input `(num_steps, input_dim)` in [-u_max, u_max], each level held `hold`
    intervals: `uniform` levels (the paper's), `prbs` levels of +-u_max (a random binary sequence,
    Ljung 1999 section 13.3), or a `multisine`, the sum of `MULTISINE_COMPONENTS` sinusoids with
    random phases at frequencies spread geometrically from one period over the signal to the
    fastest its hold allows (Pintelon and Schoukens 2012), scaled to a peak of u_max.

    Drawn and computed in float32 whatever `jax_enable_x64` says, so that a process with x64 on
    (a control study, a user's session) rebuilds the very inputs a run trained on."""
    if hold < 1:
        raise ValueError(f"hold must be >= 1, got {hold}")
    if signal not in SIGNALS:
        raise ValueError(f"signal={signal!r}; allowed: {list(SIGNALS)}")
    num_levels = -(-num_steps // hold)
    if signal == "uniform":
        levels = jax.random.uniform(key, (num_levels, input_dim), jnp.float32, minval=-u_max, maxval=u_max)
    elif signal == "prbs":
        levels = u_max * jnp.where(jax.random.bernoulli(key, jnp.float32(0.5), (num_levels, input_dim)),
                                   jnp.float32(1.0), jnp.float32(-1.0))
    else:
        levels = u_max * _multisine(key, num_levels, input_dim)
    return levels if hold == 1 else jnp.repeat(levels, hold, axis=0)[:num_steps]


def _multisine(key: Array, num_levels: int, input_dim: int) -> Array:
    """`(num_levels, input_dim)` random-phase multisines sampled once per level, peak 1."""
    # over the whole signal
    cycles = jnp.geomspace(1.0, max(num_levels / 2.0, 1.0), MULTISINE_COMPONENTS, dtype=jnp.float32)
    phases = jax.random.uniform(key, (MULTISINE_COMPONENTS, input_dim), jnp.float32, maxval=2 * jnp.pi)
    t = jnp.arange(num_levels, dtype=jnp.float32) / num_levels
    wave = jnp.sum(jnp.sin(2 * jnp.pi * cycles[None, :, None] * t[:, None, None] + phases[None]), axis=1)
    return wave / jnp.max(jnp.abs(wave), axis=0, keepdims=True)


def interval_step(system: ControlAffineSystem, x: Array, u_k: Array, dt: float, *, rtol: float, atol: float) -> Array:
    """The state after `dt` from `x` under the input `u_k` held constant (one adaptive Dopri8 solve,
    jittable); NaN where the solve failed.

    The systems are autonomous, so every interval is solved on `[0, dt]`. No check is left in the
    compiled program as a host callback (diffrax's checks of a traced `t0` and of its result, with
    `throw=True`, are), because JAX never puts an executable that holds one in its persistent
    compilation cache; `simulate` raises on the NaN instead.
    """
    import diffrax  # on first use: a second that a refused command, or a tool that simulates nothing, does not spend

    term = diffrax.ODETerm(lambda t, x, u_k: system.vector_field(x, u_k))
    sol = diffrax.diffeqsolve(
        term, diffrax.Dopri8(), 0.0, dt, dt / 4, x, args=u_k,
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol), saveat=diffrax.SaveAt(t1=True),
        max_steps=4096, throw=False,
    )
    return jnp.where(sol.result == diffrax.RESULTS.successful, sol.ys[-1], jnp.nan)


# Intervals per call of the compiled simulation. Every trajectory (any length, any batch) runs
# through this one program, BLOCK intervals at a time from the last block's state, so a run compiles
# the simulator once, not once per shape (a second per shape, of a cold run's start); each interval
# being its own solve, the states are those of one scan over the whole trajectory, bit for bit.
BLOCK = 64


@functools.partial(jax.jit, static_argnames=("system", "dt", "rtol", "atol"))
def _simulate_block(system, x0, u, dt, rtol, atol):
    """The states `(BLOCK, d)` after each of the intervals of `u (BLOCK, m)` from `x0 (d,)`."""

    def interval(x, u_k):
        x1 = interval_step(system, x, u_k, dt, rtol=rtol, atol=atol)
        return x1, x1

    return jax.lax.scan(interval, x0, u)[1]


def _trajectory(system, x0: np.ndarray, u: np.ndarray, dt: float, rtol: float, atol: float) -> np.ndarray:
    """States `(T+1, d)` of one trajectory, `_simulate_block` at a time (the last block padded with
    zero inputs, whose states are dropped); NaN from the first failed interval on."""
    steps = u.shape[0]
    padded = np.concatenate([u, np.zeros((-steps % BLOCK, u.shape[1]))])
    states, x = [x0[None]], jnp.asarray(x0)
    for start in range(0, padded.shape[0], BLOCK):
        block = np.asarray(_simulate_block(system, x, jnp.asarray(padded[start : start + BLOCK]), dt, rtol, atol))
        states.append(block)
        if not np.isfinite(block[-1]).all():
            states.append(np.full((padded.shape[0] - start - BLOCK, x0.shape[0]), np.nan))
            break
        x = jnp.asarray(block[-1])
    return np.concatenate(states)[: steps + 1]


def simulate(system: ControlAffineSystem, x0, u, dt: float, *, rtol: float = 1e-11, atol: float = 1e-13):
    """States `(T+1, d)` from `x0 (d,)` under `u (T, m)` held constant on each `[t_k, t_k + dt)`.

    Each interval is its own solve, so no step ever crosses a jump of `u`. Runs in float64
    and accepts the same leading batch dimensions on `x0` and `u` (one trajectory after another).
    """
    x0 = np.asarray(x0, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    if x0.shape[-1] != system.state_dim:
        raise ValueError(f"x0 has {x0.shape[-1]} states, system {system.name!r} has {system.state_dim}")
    if u.ndim < 2 or u.shape[-1] != system.input_dim:
        raise ValueError(f"u must be (..., T, {system.input_dim}), got {u.shape}")
    if u.shape[:-2] != x0.shape[:-1]:
        raise ValueError(f"x0 {x0.shape} and u {u.shape} must have the same leading (batch) dimensions")
    if dt <= 0:
        raise ValueError(f"dt must be positive, got {dt}")
    batch = x0.shape[:-1]
    with jax.enable_x64(True):
        xs = np.stack([_trajectory(system, x0[i], u[i], float(dt), rtol, atol) for i in np.ndindex(batch)])
    xs = xs.reshape(batch + xs.shape[1:])
    if not np.isfinite(xs).all():
        raise ValueError(f"the {system.name} simulation failed (the state left every bound, or an interval "
                         "needed more than 4096 solver steps)")
    return xs
