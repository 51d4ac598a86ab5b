"""One receding-horizon MPC solve: the input plan over the horizon that minimises tracking error in
the original state coordinates plus input effort and input-rate terms, inside the box |u_i| <= u_max.

Two solvers (docs/control_study.md §1 compares them):
- `sqp` (default): Gauss-Newton on the predictor, each step a box-constrained QP solved by qpax's
  interior point and polished on its active set; the bound holds exactly (the step is clipped to
  the box) and a step that does not lower the cost is refused. For a predictor linear in the
  inputs one step is the exact QP.
- `lm`: optimistix Levenberg-Marquardt on `u = u_max tanh(v)`; inside the box by construction.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import numbers

import jax
import jax.numpy as jnp
import optimistix as optx
import qpax

from tcblran_jax import limits
from tcblran_jax.config import ConfigError


QP_TOLERANCE = 1e-7  # the interior point's KKT residual (see `qp_tolerance`)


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
    iterations: int = 1  # Gauss-Newton (sqp) or Levenberg-Marquardt (lm) steps per interval (docs/control_study.md §3)
    solver: Solver = Solver.sqp
    qp_iterations: int = 30  # interior-point iterations per QP (sqp)
    disturbance_gain: float = 0.0  # offset-free MPC: weight of each one-step prediction error (0: off)

    def __post_init__(self):
        def need(ok: bool, what: str):
            if not ok:
                raise ConfigError(what)

        for name in ("horizon", "iterations", "qp_iterations"):
            value = getattr(self, name)
            need(_is_int(value) and value >= 1, f"control.{name}={value!r} must be an int >= 1")
        limits.check_cap("control.horizon", self.horizon, limits.MAX_HORIZON, "steps", ConfigError)
        need(_is_real(self.u_max) and self.u_max > 0, f"control.u_max={self.u_max!r} must be finite and > 0")
        for name in ("tracking_weight", "effort_weight", "rate_weight"):
            value = getattr(self, name)
            need(_is_real(value) and value >= 0, f"control.{name}={value!r} must be finite and >= 0")
        need(_is_real(self.disturbance_gain) and 0 <= self.disturbance_gain <= 1,
             f"control.disturbance_gain={self.disturbance_gain!r} must be in [0, 1]")
        need(self.solver in tuple(Solver), f"control.solver={self.solver!r}; allowed: {[s.value for s in Solver]}")
        object.__setattr__(self, "solver", Solver(self.solver))


def _is_int(value) -> bool:
    """An int, not a bool (which Python counts as one)."""
    return isinstance(value, int) and not isinstance(value, bool)


def _is_real(value) -> bool:
    """A finite real number, not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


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
    point, then `polish`), with the interior point's iteration count."""
    n = u.size
    gauss_newton = jac.T @ jac
    # qpax's tolerances are absolute: scale the QP to a unit mean curvature (the minimiser is the
    # same), with a relative damping that keeps it strictly convex
    scale = 1.0 / (jnp.trace(gauss_newton) / n + 1e-30)
    hessian, gradient = scale * gauss_newton + 1e-9 * jnp.eye(n), scale * (jac.T @ r)
    box = jnp.concatenate([jnp.eye(n), -jnp.eye(n)])
    h = jnp.concatenate([mpc.u_max - u, mpc.u_max + u])
    with jax.numpy_rank_promotion("allow"):  # qpax relies on NumPy's implicit rank promotion
        d, slack, dual, *_, iters = qpax.solve_qp(hessian, gradient, jnp.zeros((0, n)), jnp.zeros((0,)), box, h,
                                                  max_iter=mpc.qp_iterations,
                                                  solver_tol=qp_tolerance(mpc, hessian, gradient))
    return polish(hessian, gradient, d, -mpc.u_max - u, mpc.u_max - u, dual > slack), iters


def qp_tolerance(mpc: MPC, hessian, gradient):
    """`QP_TOLERANCE`, loosened only as far as qpax can meet it.

    qpax floors its slacks and multipliers at sqrt(eps) (1.5e-8 in float64), so its
    complementarity residual cannot fall below sqrt(eps) times the largest multiplier. At a
    solution a bound's multiplier is `|(hessian d + gradient)_i| <= |gradient|_inf + |hessian|_inf
    2 u_max`. Below twice that floor a tolerance is never met, and every QP whose bounds hold with
    large multipliers (a saturated input) would run to `qp_iterations`.
    """
    multipliers = jnp.max(jnp.abs(gradient)) + 2.0 * mpc.u_max * jnp.max(jnp.sum(jnp.abs(hessian), axis=1))
    floor = math.sqrt(float(jnp.finfo(hessian.dtype).eps))
    return jnp.maximum(QP_TOLERANCE, 2.0 * floor * (1.0 + multipliers))


def polish(hessian, gradient, d, lower, upper, active):
    """The exact minimiser on the active set an interior point found, where it is one (else `d`).

    `active (2n,)` marks the upper then the lower bounds the interior point holds active. With
    those fixed, the free entries solve `hessian_ff d_f = -(gradient + hessian d_fixed)_f`; the
    result is kept if it stays inside the box, its multipliers have the right sign, and it does not
    cost more. This is OSQP's solution polishing, which qpax does not have.
    """
    n = d.size
    at_upper, at_lower = active[:n], active[n:] & ~active[:n]
    fixed = at_upper | at_lower
    bound = jnp.where(at_upper, upper, lower) * fixed
    system = jnp.where(fixed[:, None] | fixed[None, :], jnp.eye(n, dtype=d.dtype), hessian)
    rhs = jnp.where(fixed, bound, -(gradient + hessian @ bound))
    polished = jnp.linalg.solve(system, rhs)
    slope = hessian @ polished + gradient  # the cost's gradient: <= 0 at an upper bound, >= 0 at a lower
    cost = lambda v: 0.5 * v @ hessian @ v + gradient @ v  # noqa: E731
    ok = (jnp.all(jnp.isfinite(polished)) & jnp.all((polished >= lower) & (polished <= upper))
          & jnp.all(jnp.where(at_upper, slope <= 0, True)) & jnp.all(jnp.where(at_lower, slope >= 0, True))
          & (cost(polished) <= cost(d)))
    return jnp.where(ok, polished, d)


def _lm(mpc: MPC, residual, u0):
    edge = 1.0 - 1e-6
    v0 = jnp.arctanh(jnp.clip(u0 / mpc.u_max, -edge, edge))
    solver = optx.LevenbergMarquardt(rtol=1e-6, atol=1e-9)
    sol = optx.least_squares(lambda v, _: residual(mpc.u_max * jnp.tanh(v)), solver, v0,
                             max_steps=mpc.iterations, throw=False)
    return mpc.u_max * jnp.tanh(sol.value), jnp.asarray(sol.stats["num_steps"], jnp.int32)
