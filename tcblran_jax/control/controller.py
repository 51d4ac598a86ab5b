"""MPC for a plant of your own: a step controller (`u = ctrl.step(y, reference)`), and closed loops
on a plant given as a function `x_next = f(x, u)` (docs/control.md, "Your own plant")."""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from tcblran_jax.config import ConfigError
from tcblran_jax.control.mpc import MPC
from tcblran_jax.control.predictors import Predictor
from tcblran_jax.control.step import Memory, initial_memory, mpc_step
from tcblran_jax.data import DataError

_step = jax.jit(mpc_step, static_argnums=0)  # compiled once per controller setting and shapes


class Controller:
    """Receding-horizon MPC as a step function: each `step(y, reference)` solves the horizon's plan
    from the measurement and returns its first input, to apply for one interval.

    It carries what the next step needs: the input applied last (the rate cost), the shifted plan
    (the next warm start) and, with `mpc.disturbance_gain`, offset-free MPC's estimate, which reads
    the measured states as `y @ state_basis`. `reset()` forgets them (a new episode). The solve is
    compiled at the first step and runs in float64; `plan` and `iterations` hold the last step's.
    """

    def __init__(self, mpc: MPC, predictor: Predictor, state_basis=None):
        if not isinstance(mpc, MPC) or not isinstance(predictor, Predictor):
            raise ConfigError("Controller(mpc, predictor): an MPC and a Predictor (tj.control.learned_predictor, ...)")
        if predictor.members is not None:
            raise ConfigError(f"the predictor stacks {predictor.members} members: control one at a time "
                              "(predictor.member(i)) or an ensemble (learned_predictor(model, basis, 'median'))")
        if mpc.disturbance_gain and state_basis is None:
            raise ConfigError("offset-free MPC (disturbance_gain > 0) reads the measured states: pass state_basis (n, d)")
        self.mpc, self.predictor = mpc, predictor
        self.state_basis = None if state_basis is None else np.asarray(state_basis, np.float64)
        self.reset()

    def reset(self) -> None:
        """Forget the last input, the warm start and the disturbance estimate."""
        self._memory: Memory | None = None
        self.steps = 0
        self.plan, self.iterations = None, None

    def step(self, y, reference) -> np.ndarray:
        """The input `(m,)` to apply now, from the measurement `y (n,)` towards `reference`: the
        states wanted at the next steps `(K, d)` (K < horizon scores those K, the end of a task; the
        last is held to fill the horizon), or one state `(d,)` to hold (regulation)."""
        y, target, scored = self._problem(y, reference)
        with jax.enable_x64(True):
            memory = self._memory or initial_memory(self.mpc.horizon, self.predictor.input_dim, target.shape[1])
            measured = y @ self.state_basis if self.state_basis is not None else jnp.zeros(target.shape[1])
            u_plan, iterations, memory = _step(self.mpc, self.predictor, jnp.asarray(y), jnp.asarray(measured),
                                               jnp.asarray(target), jnp.asarray(scored), memory,
                                               jnp.asarray(self.steps == 0))
        self._memory, self.steps = memory, self.steps + 1
        self.plan, self.iterations = np.asarray(u_plan), int(iterations)
        return self.plan[0].copy()

    def _problem(self, y, reference):
        """The checked measurement, the horizon's target `(H, d)` and its scored steps `(H,)`."""
        y, ref = _finite("y", y), _finite("reference", reference)
        if y.ndim != 1:
            raise DataError(f"y: shape {y.shape}, expected one measurement (n,)")
        if ref.ndim == 1:
            ref = ref[None]
        if ref.ndim != 2 or ref.shape[0] < 1:
            raise DataError(f"reference: shape {ref.shape}, expected the next states (K, d) or one state (d,)")
        H = self.mpc.horizon
        ref = ref[:H]
        scored = (np.arange(H) < (ref.shape[0] if np.ndim(reference) == 2 else H)).astype(np.float64)
        target = np.concatenate([ref, np.repeat(ref[-1:], H - ref.shape[0], axis=0)])
        if self.state_basis is not None and self.state_basis.shape != (y.shape[0], target.shape[1]):
            raise DataError(f"state_basis: shape {self.state_basis.shape}, expected (n={y.shape[0]}, d={target.shape[1]})")
        return y, target, scored


def _finite(name: str, a) -> np.ndarray:
    try:
        a = np.asarray(a, np.float64)
    except (TypeError, ValueError):
        raise DataError(f"{name}: not an array of numbers") from None
    if not np.all(np.isfinite(a)):
        raise DataError(f"{name} is not finite")
    return a


@dataclasses.dataclass(frozen=True)
class FunctionPlant:
    """A plant of your own: `step(x, u) -> x_next` (a Python or JAX function of NumPy arrays) over one
    control interval, measured as `y = x @ state_basis.T` (None: the states themselves)."""

    step: Callable
    state_basis: np.ndarray | None = None

    def measure(self, x: np.ndarray) -> np.ndarray:
        return x if self.state_basis is None else x @ np.asarray(self.state_basis).T


def function_loop(mpc: MPC, predictor: Predictor, plant: FunctionPlant, x0: np.ndarray, reference: np.ndarray):
    """Closed loops `(x, u, iterations)` on a function plant, a `Controller` per initial state (and
    per member of a stacked predictor), one Python step at a time."""
    members = [predictor] if predictor.members is None else [predictor.member(i) for i in range(predictor.members)]
    out = [[_episode(mpc, p, plant, x, ref) for x, ref in zip(x0, reference)] for p in members]
    stacked = [np.stack([np.stack([episode[j] for episode in per_ic]) for per_ic in out]) for j in range(3)]
    return stacked if predictor.members is not None else [a[0] for a in stacked]


def _episode(mpc: MPC, predictor: Predictor, plant: FunctionPlant, x0, ref):
    ctrl = Controller(mpc, predictor, plant.state_basis)
    xs, us, iterations = [np.asarray(x0, np.float64)], [], []
    for k in range(ref.shape[0] - 1):
        u = ctrl.step(plant.measure(xs[-1]), ref[k + 1 : k + 1 + mpc.horizon])
        x_next = _finite("the plant's next state", plant.step(xs[-1], u))
        if x_next.shape != xs[-1].shape:
            raise DataError(f"the plant returned a state of shape {x_next.shape}, expected {xs[-1].shape}")
        xs.append(x_next)
        us.append(u)
        iterations.append(ctrl.iterations)
    return np.stack(xs), np.stack(us), np.asarray(iterations)
