"""One receding-horizon MPC solve: the input plan over the horizon that minimises tracking error in
the original state coordinates plus input effort and input-rate terms, inside the box |u_i| <= u_max.

Two solvers (docs/control.md compares them):
- `sqp` (default): Gauss-Newton on the predictor, each step a box-constrained QP solved by qpax's
  interior point; the bound holds exactly (the step is clipped to the box) and a step that does
  not lower the cost is refused. For a predictor linear in the inputs one step is the exact QP.
- `lm`: optimistix Levenberg-Marquardt on `u = u_max tanh(v)`; inside the box by construction.
"""

from __future__ import annotations

import dataclasses
import enum
import math

import jax
import jax.numpy as jnp
import optimistix as optx
import qpax

from tcblran_jax.config import ConfigError


class Solver(enum.StrEnum):
    sqp = "sqp"
    lm = "lm"


@dataclasses.dataclass(frozen=True)
class MPC:
    """The controller's settings (hashable: a jit static). Weights multiply squared terms."""

    horizon: int = 20
    u_max: float = 0.15
    tracking_weight: float = 1.0
    effort_weight: float = 1e-4
    rate_weight: float = 1e-4
    iterations: int = 3  # Gauss-Newton (sqp) or Levenberg-Marquardt (lm) steps per control interval
    solver: Solver = Solver.sqp
    qp_iterations: int = 30  # interior-point iterations per QP (sqp)
    disturbance_gain: float = 0.0  # offset-free MPC: weight of each one-step prediction error (0: off)

    def __post_init__(self):
        def need(ok: bool, what: str):
            if not ok:
                raise ConfigError(what)

        need(isinstance(self.horizon, int) and self.horizon >= 1, f"control.horizon={self.horizon!r} must be an int >= 1")
        need(math.isfinite(self.u_max) and self.u_max > 0, f"control.u_max={self.u_max!r} must be finite and > 0")
        for name in ("tracking_weight", "effort_weight", "rate_weight"):
            value = getattr(self, name)
            need(math.isfinite(value) and value >= 0, f"control.{name}={value!r} must be finite and >= 0")
        need(isinstance(self.iterations, int) and self.iterations >= 1, f"control.iterations={self.iterations!r} must be an int >= 1")
        need(math.isfinite(self.disturbance_gain) and 0 <= self.disturbance_gain <= 1,
             f"control.disturbance_gain={self.disturbance_gain!r} must be in [0, 1]")
        need(self.solver in tuple(Solver), f"control.solver={self.solver!r}; allowed: {[s.value for s in Solver]}")
        object.__setattr__(self, "solver", Solver(self.solver))


def residuals(mpc: MPC, predictor, y, target, scored, u_prev, u):
    """The stacked residuals whose half squared norm is the cost of the plan `u (H, m)`; `scored (H,)`
    is 1 for the steps whose state is tracked, 0 past the end of the task (a shrinking horizon)."""
    return _residuals_of(mpc, predictor.states(y, u)[1:], target, scored, u_prev, u)


def linearised_residuals(mpc: MPC, predictor, y, target, scored, u_prev, u):
    """`residuals` at the plan `u (H, m)` and their Jacobian `(R, H m)`, from the predictor's
    states and state Jacobian (`Predictor.states_and_jacobian`)."""
    x, jac_x = predictor.states_and_jacobian(y, u)
    # The residuals are affine in the states and the plan, so their Jacobian is written out block
    # by block, in `_residuals_of`'s order: jax.jacfwd through them added about 0.1 ms to each
    # linearisation (the states' Jacobian takes about 0.35 ms for one learned model).
    n = u.size
    eye = jnp.eye(n, dtype=u.dtype)
    tracking = (scored[:, None, None, None] * jac_x[1:]).reshape(-1, n).astype(u.dtype)
    rate = eye - jnp.eye(n, k=-u.shape[1], dtype=u.dtype)  # du_k = u_k - u_{k-1}
    jac = jnp.concatenate([math.sqrt(mpc.tracking_weight) * tracking, math.sqrt(mpc.effort_weight) * eye,
                           math.sqrt(mpc.rate_weight) * rate])
    return jac, _residuals_of(mpc, x[1:], target, scored, u_prev, u)


def _residuals_of(mpc: MPC, x, target, scored, u_prev, u):
    du = u - jnp.concatenate([u_prev[None], u[:-1]])
    return jnp.concatenate([math.sqrt(mpc.tracking_weight) * (scored[:, None] * (x - target)).ravel(),
                            math.sqrt(mpc.effort_weight) * u.ravel(), math.sqrt(mpc.rate_weight) * du.ravel()])


def plan(mpc: MPC, predictor, y, target, u_prev, u_warm, scored=None):
    """The plan `(H, m)` from measurement `y (n,)` towards `target (H, d)` (the states at steps
    1..H), after the last applied input `u_prev (m,)`, warm-started at `u_warm (H, m)`, scoring
    the steps where `scored (H,)` is 1 (default all); with the solver's inner iteration count."""
    shape = u_warm.shape
    scored = jnp.ones(shape[:1], target.dtype) if scored is None else scored
    problem = (mpc, predictor, y, target, scored, u_prev)
    residual = lambda flat: residuals(*problem, flat.reshape(shape))  # noqa: E731
    start = jnp.clip(u_warm, -mpc.u_max, mpc.u_max).ravel()
    if mpc.solver == Solver.sqp:
        u, iterations = _sqp(mpc, lambda flat: linearised_residuals(*problem, flat.reshape(shape)), residual, start)
    else:
        u, iterations = _lm(mpc, residual, start)
    return jnp.clip(u, -mpc.u_max, mpc.u_max).reshape(shape), iterations


def _sqp(mpc: MPC, linearise, residual, u0):
    """`mpc.iterations` Gauss-Newton steps from `u0`, each kept only if it does not raise the cost.
    A step's candidate is checked with the residuals its own linearisation computes, which the next
    step needs anyway; only the last candidate is checked by a residual evaluation alone."""
    def propose(u, jac, r):
        d, iters = gauss_newton_step(mpc, jac.astype(u.dtype), r.astype(u.dtype), u)
        return jnp.clip(u + d, -mpc.u_max, mpc.u_max), iters

    def step(carry, _):
        u, jac, r, count = carry
        candidate, iters = propose(u, jac, r)
        jac_c, r_c = linearise(candidate)
        better = jnp.sum(jnp.square(r_c)) <= jnp.sum(jnp.square(r))
        keep = lambda new, old: jnp.where(better, new, old)  # noqa: E731
        return (keep(candidate, u), keep(jac_c, jac), keep(r_c, r), count + iters), None

    jac, r = linearise(u0)
    (u, jac, r, count), _ = jax.lax.scan(step, (u0, jac, r, jnp.zeros((), jnp.int32)), None,
                                         length=mpc.iterations - 1)
    candidate, iters = propose(u, jac, r)
    better = jnp.sum(jnp.square(residual(candidate))) <= jnp.sum(jnp.square(r))
    return jnp.where(better, candidate, u), count + iters


def gauss_newton_step(mpc: MPC, jac, r, u):
    """The step `d` from `u` that minimises `||r + jac d||^2` inside the box (qpax's interior
    point), with its iteration count."""
    n = u.size
    gauss_newton = jac.T @ jac
    # qpax's tolerances are absolute: scale the QP to a unit mean curvature (the minimiser is the
    # same), with a relative damping that keeps it strictly convex
    scale = 1.0 / (jnp.trace(gauss_newton) / n + 1e-30)
    box = jnp.concatenate([jnp.eye(n), -jnp.eye(n)])
    h = jnp.concatenate([mpc.u_max - u, mpc.u_max + u])
    with jax.numpy_rank_promotion("allow"):  # qpax relies on NumPy's implicit rank promotion
        d, *_, iters = qpax.solve_qp(scale * gauss_newton + 1e-9 * jnp.eye(n), scale * (jac.T @ r),
                                     jnp.zeros((0, n)), jnp.zeros((0,)), box, h,
                                     max_iter=mpc.qp_iterations, solver_tol=1e-7)
    return d, iters


def _lm(mpc: MPC, residual, u0):
    edge = 1.0 - 1e-6
    v0 = jnp.arctanh(jnp.clip(u0 / mpc.u_max, -edge, edge))
    solver = optx.LevenbergMarquardt(rtol=1e-6, atol=1e-9)
    sol = optx.least_squares(lambda v, _: residual(mpc.u_max * jnp.tanh(v)), solver, v0,
                             max_steps=mpc.iterations, throw=False)
    return mpc.u_max * jnp.tanh(sol.value), jnp.asarray(sol.stats["num_steps"], jnp.int32)
