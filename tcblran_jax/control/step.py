"""One receding-horizon control step, and what a controller carries from one step to the next:
the shared core of the simulated closed loop (`loop`) and of the step controller for a plant of
your own (`controller`)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from tcblran_jax.control.mpc import MPC, plan
from tcblran_jax.control.predictors import Predictor


class Disturbance(NamedTuple):
    """Offset-free MPC's estimate (the constant output disturbance of Muske and Badgwell, 2002):
    `disturbance (d,)` is added to every predicted state; `predicted (d,)` is the state the last
    plan predicted for now, disturbance included."""

    disturbance: jax.Array
    predicted: jax.Array

    def update(self, gain: float, measured, has_prediction) -> "Disturbance":
        """Move the disturbance by `gain` times the one-step prediction error (none at the first step)."""
        error = jnp.where(has_prediction, measured - self.predicted, 0.0)
        return self._replace(disturbance=self.disturbance + gain * error)

    def predict(self, predictor: Predictor, y, u_first) -> "Disturbance":
        """The next state predicted under the input about to be applied."""
        nxt = predictor.states(y, u_first)[1].astype(self.disturbance.dtype)
        return self._replace(predicted=nxt + self.disturbance)


class Memory(NamedTuple):
    """What a controller carries between steps: the input applied last `u_prev (m,)`, the shifted
    plan that warm-starts the next solve `warm (H, m)`, and offset-free MPC's estimate."""

    u_prev: jax.Array
    warm: jax.Array
    estimate: Disturbance


def initial_memory(horizon: int, input_dim: int, state_dim: int) -> Memory:
    """Before the first step: no input applied, the zero plan, no disturbance (float64)."""
    zeros = lambda *shape: jnp.zeros(shape, jnp.float64)  # noqa: E731
    return Memory(zeros(input_dim), zeros(horizon, input_dim), Disturbance(zeros(state_dim), zeros(state_dim)))


def mpc_step(mpc: MPC, predictor: Predictor, y, measured, target, scored, memory: Memory, first):
    """One step from the measurement `y (n,)` (and its states `measured (d,)`, which offset-free
    MPC compares with its last prediction) towards `target (H, d)` (the states at steps 1..H),
    scoring the steps where `scored (H,)` is 1; `first` is true at the first step. Returns the plan
    `(H, m)` (its first input is to be applied), the solver's inner iterations and the memory after
    applying it."""
    estimate = memory.estimate
    if mpc.disturbance_gain:
        estimate = estimate.update(mpc.disturbance_gain, measured, jnp.logical_not(first))
        target = target - estimate.disturbance[None]  # the same as adding it to every predicted state
    u_plan, iterations = plan(mpc, predictor, y, target, memory.u_prev, memory.warm, scored)
    if mpc.disturbance_gain:
        estimate = estimate.predict(predictor, y, u_plan[:1])
    warm = jnp.concatenate([u_plan[1:], u_plan[-1:]])  # the shifted plan
    return u_plan, iterations, Memory(u_plan[0], warm, estimate)
