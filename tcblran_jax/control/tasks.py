"""The control tasks, their references and their scores (docs/control.md).

- `regulate`: from each initial state to rest at the stable rest state of the well it starts in
  (pendulum: hanging at rest; Duffing: the bottom of its well). The Van der Pol oscillator's rest
  state, the origin, is unstable and out of reach within the input bound from the limit cycle: there
  the task minimises the distance to it, the oscillation's size.
- `track`: follow the true system's response to a hidden admissible input from the same initial
  state (feasible by construction).
"""

from __future__ import annotations

import enum
import functools

import jax
import jax.numpy as jnp
import numpy as np

from tcblran_jax import evaluate as eval_lib
from tcblran_jax.config import ConfigError
from tcblran_jax.systems import ControlAffineSystem


class Task(enum.StrEnum):
    regulate = "regulate"
    track = "track"


def rest_state(system: ControlAffineSystem, x0) -> np.ndarray:
    """The rest states `(N, 2)` of a `[position, velocity]` system from initial states `x0 (N, 2)`:
    where the unforced acceleration at zero velocity, followed as a gradient flow from the initial
    position, comes to zero (the bottom of the potential well the position lies in)."""
    if system.state_dim != 2:
        raise ConfigError(f"control=regulate needs a [position, velocity] system; {system.name!r} has "
                          f"{system.state_dim} states")
    with jax.enable_x64(True):
        positions = np.asarray(_descend(system, jnp.asarray(np.asarray(x0, np.float64)[:, 0])))
    return np.stack([positions, np.zeros_like(positions)], axis=1)


@functools.partial(jax.jit, static_argnames=("system",))
def _descend(system, positions):
    def acceleration(p):
        x = jnp.stack([p, jnp.zeros_like(p)])
        return system.drift(x, dict(system.params))[1]

    def step(_, p):  # explicit Euler on p' = a(p), step 1e-2: stable for |da/dp| < 200
        return p + 1e-2 * jax.vmap(acceleration)(p)

    return jax.lax.fori_loop(0, 20_000, step, positions)


def reference(task: Task, system: ControlAffineSystem, eval_x) -> np.ndarray:
    """`(N, K+1, d)`: the test trajectories `eval_x` themselves (`track`) or their first states'
    rest states held (`regulate`)."""
    eval_x = np.asarray(eval_x, np.float64)
    if Task(task) == Task.track:
        return eval_x
    rest = rest_state(system, eval_x[:, 0])
    return np.broadcast_to(rest[:, None], eval_x.shape).copy()


def task_errors(task: Task, x, ref) -> tuple[np.ndarray, np.ndarray]:
    """The closed loop's score `(...)` and its error vs time `(..., K)` over steps 1..K: the paper's
    relative error against the reference (`track`), or the distance to the rest state (`regulate`)."""
    x, ref = np.asarray(x)[..., 1:, :], np.asarray(ref)[..., 1:, :]
    with np.errstate(invalid="ignore", over="ignore"):
        if Task(task) == Task.track:
            vs_time = eval_lib.relative_error_vs_time(x, ref)
        else:
            vs_time = np.linalg.norm(x - ref, axis=-1)
            vs_time = np.where(np.isfinite(vs_time), vs_time, np.inf)
    return vs_time.mean(axis=-1), vs_time
