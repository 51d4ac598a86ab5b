"""MPC: the solve against scipy's bounded least squares, the predictors against the models'
own predictions, the oracle's closed loop, bounds, one compile, and one-line refusals."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.optimize import lsq_linear

from tcblran_jax import control, model as model_lib, peers, systems
from tcblran_jax.config import ConfigError
from tcblran_jax.control import loop as loop_lib
from tcblran_jax.control import mpc as mpc_lib
from tcblran_jax.control.mpc import MPC, plan
from tcblran_jax.data import DataError, Scaler, lift_matrix
from tcblran_jax.loading import from_parts

DT = 0.1


@pytest.fixture(scope="module")
def pendulum():
    """The pendulum, a 6-channel lift and 3 true test trajectories of 25 steps under |u| <= 0.15."""
    system = systems.pendulum()
    Q = lift_matrix(jax.random.key(1), 6, 2)
    u = np.asarray(jax.random.uniform(jax.random.key(2), (3, 25, 1), minval=-0.15, maxval=0.15))
    x0 = np.array([[0.6, 0.0], [-0.3, 1.0], [0.1, -0.5]])
    return system, Q, systems.simulate(system, x0, u, DT)


@pytest.fixture(scope="module")
def learned(pendulum):
    """An untrained 3-seed model of the lifted pendulum (random weights: a fixed nonlinear predictor)."""
    spec = model_lib.ModelSpec(obs_dim=6, input_dim=1, latent_dim=4, hidden=8, dt=DT)
    params = jax.vmap(lambda k: model_lib.init_params(spec, k))(jax.random.split(jax.random.key(0), 3))
    return from_parts(spec, params, Scaler(np.array(-2.0), np.array(4.0)), [False, True, False])


def test_oracle_tracks_the_reference_to_near_zero_error(pendulum):
    system, Q, x = pendulum
    plant = control.Plant(system, Q, DT)
    mpc = MPC(horizon=8, effort_weight=0.0, rate_weight=0.0)
    loop = control.closed_loop(mpc, control.oracle_predictor(system, Q, DT), plant, x[:, 0], x)
    error, _ = control.task_errors("track", loop.x, x)
    free, _ = control.task_errors("track", control.free_response(plant, x[:, 0], 25), x)
    assert np.all(error < 0.02 * free) and np.all(error < 1e-3)


def test_measurement_noise_reaches_the_controller_and_scales_its_inputs(pendulum):
    """At rest on a zero reference the clean loop applies u = 0; with measurement noise it reacts to
    the noise (its own draws per initial state), and in this linear regime its inputs scale with
    `noise_std` (the same draws)."""
    system, Q, _ = pendulum
    x0, reference = np.zeros((2, 2)), np.zeros((2, 11, 2))
    oracle, mpc = control.oracle_predictor(system, Q, DT), MPC(horizon=5)
    u = {s: control.closed_loop(mpc, oracle, control.Plant(system, Q, DT, noise_std=s), x0, reference).u
         for s in (0.0, 1e-4, 2e-4)}
    assert np.abs(u[0.0]).max() < 1e-12
    assert np.abs(u[1e-4]).min() > 0 and not np.allclose(u[1e-4][0], u[1e-4][1])
    np.testing.assert_allclose(u[2e-4], 2 * u[1e-4], rtol=1e-4)


def _biased_states(static, p, y, u):
    """The wrapped predictor's states, off by the constant `p["bias"]` in every state."""
    forward, inner = static
    return forward(inner, p, y, u) + p["bias"][None]


@pytest.mark.parametrize("gain", [pytest.param(1.0, marks=pytest.mark.slow), 0.5])
def test_offset_free_mpc_removes_a_constant_model_bias(pendulum, gain):
    """A model off by a constant leaves plain MPC that offset from the reference; the offset-free
    estimate learns the constant (exactly, one step after the first, with gain 1) and tracks like the oracle."""
    system, Q, x = pendulum
    plant = control.Plant(system, Q, DT)
    oracle = control.oracle_predictor(system, Q, DT)
    biased = dataclasses.replace(oracle, forward=_biased_states, static=(oracle.forward, oracle.static),
                                 params=oracle.params | {"bias": jnp.array([0.05, -0.03])})
    errors = {}
    for name, predictor, g in (("oracle", oracle, 0.0), ("plain", biased, 0.0), ("offset_free", biased, gain)):
        mpc = MPC(horizon=8, effort_weight=0.0, rate_weight=0.0, disturbance_gain=g)
        loop = control.closed_loop(mpc, predictor, plant, x[:, 0], x)
        errors[name] = np.abs(loop.x[:, 15:] - x[:, 15:]).max()  # once the estimate has settled
    assert errors["plain"] > 0.02
    assert errors["offset_free"] < 0.1 * errors["plain"] and errors["offset_free"] < 5 * errors["oracle"] + 1e-3


def _linear_predictor(A, B):
    """x+ = A x + B u as a DMDc peer with the identity lift (linear in the inputs)."""
    d = A.shape[0]
    model = peers.DMDcModel(basis=np.eye(d), A=A, B=B, rank=d, ridge=0.0)
    return control.peer_predictor(model, np.eye(d))


def test_first_input_matches_scipy_bounded_least_squares():
    rng = np.random.default_rng(0)
    d, m, H, u_max = 3, 2, 6, 0.2
    A = 0.9 * np.linalg.qr(rng.normal(size=(d, d)))[0]
    B = rng.normal(size=(d, m))
    y, target, u_prev = rng.normal(size=d), 2.0 * rng.normal(size=(H, d)), np.array([0.1, -0.1])
    mpc = MPC(horizon=H, u_max=u_max, effort_weight=0.03, rate_weight=0.02, iterations=1)
    with jax.enable_x64(True):
        u_plan, _ = jax.jit(lambda *a: plan(mpc, _linear_predictor(A, B), *a))(y, target, u_prev, np.zeros((H, m)))
    # the same problem stacked by hand: x_k = A^k y + sum_j A^(k-1-j) B u_j, then three residual blocks
    blocks = np.zeros((H, d, H, m))
    for k in range(H):
        for j in range(k + 1):
            blocks[k, :, j] = np.linalg.matrix_power(A, k - j) @ B
    free = np.stack([np.linalg.matrix_power(A, k + 1) @ y for k in range(H)])
    rate = np.eye(H * m) - np.eye(H * m, k=-m)
    M = np.vstack([blocks.reshape(H * d, H * m), np.sqrt(0.03) * np.eye(H * m), np.sqrt(0.02) * rate])
    rhs = np.concatenate([(target - free).ravel(), np.zeros(H * m), np.sqrt(0.02) * np.r_[u_prev, np.zeros((H - 1) * m)]])
    reference = lsq_linear(M, rhs, bounds=(-u_max, u_max), tol=1e-12).x.reshape(H, m)
    assert np.any(np.isclose(np.abs(reference), u_max))  # the bound is active somewhere
    np.testing.assert_allclose(np.asarray(u_plan), reference, atol=1e-7)


@pytest.mark.parametrize("far", [0.1, 1.0, 100.0])
def test_box_qp_step_is_exact_and_stops_before_the_cap(far):
    """`gauss_newton_step` against scipy's bounded least squares on ill-conditioned problems, from
    nearly unconstrained (`far` small) to every bound held with large multipliers (`far` large),
    where qpax alone never meets an absolute tolerance (its multipliers are floored)."""
    rng = np.random.default_rng(int(far * 10))
    n, mpc = 12, MPC(horizon=12, u_max=0.15)
    jac = rng.normal(size=(30, n)) @ np.diag(np.logspace(0, -3, n))  # condition number 1e3
    r, u = far * rng.normal(size=30), rng.uniform(-0.1, 0.1, n)
    with jax.enable_x64(True):
        d, iterations = jax.jit(lambda *a: mpc_lib.gauss_newton_step(mpc, *a))(jac, r, u)
    reference = lsq_linear(jac, -r, bounds=(-0.15 - u, 0.15 - u), tol=1e-14, lsq_solver="exact").x
    np.testing.assert_allclose(np.asarray(d), reference, atol=1e-7)
    assert int(iterations) < mpc.qp_iterations


@settings(max_examples=8, deadline=None)
@given(scale=st.floats(0.1, 20.0), seed=st.integers(0, 2**16), u_max=st.sampled_from([0.05, 0.15, 1.0]))
def test_plans_never_leave_the_box(learned, scale, seed, u_max):
    rng = np.random.default_rng(seed)
    Q = np.linalg.qr(rng.normal(size=(6, 2)))[0]
    predictor = control.learned_predictor(learned, Q).member(0)
    y, target = scale * rng.normal(size=6), scale * rng.normal(size=(5, 2))
    warm = 3 * u_max * rng.normal(size=(5, 1))  # a warm start outside the box too
    with jax.enable_x64(True):
        u_plan, _ = _plan_for(u_max)(predictor, y, target, np.zeros(1), warm)
    assert np.all(np.abs(np.asarray(u_plan)) <= u_max)


@functools.lru_cache(maxsize=None)
def _plan_for(u_max):
    mpc = MPC(horizon=5, u_max=u_max)
    return jax.jit(lambda p, *a: plan(mpc, p, *a))


def test_learned_predictor_is_the_models_prediction(learned, pendulum):
    _, Q, x = pendulum
    y0, u = x[0, 0] @ Q.T, np.asarray(jax.random.uniform(jax.random.key(3), (7, 1), minval=-1, maxval=1))
    with jax.enable_x64(True):
        per_seed = control.learned_predictor(learned, Q)
        states = np.stack([per_seed.member(s).states(jnp.asarray(y0), jnp.asarray(u)) for s in range(3)])
        median = np.asarray(control.learned_predictor(learned, Q, "median").states(jnp.asarray(y0), jnp.asarray(u)))
    np.testing.assert_allclose(states, np.asarray(learned.predict(y0, u)) @ Q, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(median, np.asarray(learned.predict(y0, u, "median")) @ Q, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("ensemble", [None, pytest.param("median", marks=pytest.mark.slow)])  # "mean" shares all but `ensemble_of`'s reduction
def test_linearised_residuals_match_forward_mode_of_the_residuals(learned, pendulum, ensemble):
    """The learned predictors' chained Jacobian (forward through the latents, reverse through the
    decoder), through the residuals, against `jax.jacfwd` of the residuals themselves."""
    _, Q, x = pendulum
    mpc, H = MPC(horizon=6, effort_weight=1e-2, rate_weight=1e-1), 6
    predictor = control.learned_predictor(learned, Q, ensemble)
    predictor = predictor.member(0) if ensemble is None else predictor
    assert predictor.jacobian is not None
    with jax.enable_x64(True):
        y, target = jnp.asarray(x[0, 0] @ Q.T), jnp.asarray(x[0, 1:H + 1])
        u = jnp.asarray(jax.random.uniform(jax.random.key(5), (H, 1), minval=-0.15, maxval=0.15), jnp.float64)
        problem = (mpc, predictor, y, target, jnp.ones(H), jnp.array([0.05]))
        jac, r = mpc_lib.linearised_residuals(*problem, u)
        reference = jax.jacfwd(lambda v: mpc_lib.residuals(*problem, v.reshape(H, 1)))(u.ravel())
        np.testing.assert_array_equal(np.asarray(r), np.asarray(mpc_lib.residuals(*problem, u)))
    np.testing.assert_allclose(np.asarray(jac), np.asarray(reference), rtol=1e-5, atol=1e-6)
    assert np.abs(np.asarray(jac)[: H * 2]).max() > 1e-3  # the tracking rows depend on the plan


@pytest.mark.parametrize("name", ["dmdc", "edmdc", "bilinear_edmd", "edmdc_relift", "bilinear_edmd_relift"])
def test_peer_predictor_is_the_peers_prediction(pendulum, name):
    system, Q, x = pendulum
    u = np.asarray(jax.random.uniform(jax.random.key(4), (60, 1), minval=-0.15, maxval=0.15))
    y = systems.simulate(system, np.array([0.7, 0.0]), u, DT) @ Q.T
    fitted = peers.PEERS[name](y, u, rank=2, degree=2, ridge=1e-6) if name != "dmdc" else peers.PEERS[name](y, u, rank=2)
    with jax.enable_x64(True):
        states = np.asarray(control.peer_predictor(fitted, Q).states(jnp.asarray(y[0]), jnp.asarray(u[:10])))
    np.testing.assert_allclose(states, peers.predict(fitted, y[:1], u[None, :10])[0] @ Q, rtol=1e-9, atol=1e-9)


def test_rest_states_are_the_bottoms_of_the_wells():
    pend = control.rest_state(systems.pendulum(), np.array([[0.77, 0.3], [-1.2, 0.0]]))
    np.testing.assert_allclose(pend, np.zeros((2, 2)), atol=1e-9)
    duffing = systems.duffing(alpha=-1.0, beta=2.0)  # wells at +-sqrt(-alpha / beta)
    well = control.rest_state(duffing, np.array([[0.3, 0.0], [-0.2, 1.0]]))
    np.testing.assert_allclose(well[:, 0], [np.sqrt(0.5), -np.sqrt(0.5)], atol=1e-9)


def test_the_closed_loop_compiles_once(pendulum, learned):
    system, Q, x = pendulum
    plant = control.Plant(system, Q, DT)
    mpc, predictor = MPC(horizon=4), control.learned_predictor(learned, Q)
    control.closed_loop(mpc, predictor, plant, x[:, 0], x[:, :6])
    before = loop_lib._run._cache_size()
    out = control.closed_loop(mpc, predictor, plant, x[:, 0] + 0.1, 0.5 * x[:, :6])  # new values, same shapes
    assert loop_lib._run._cache_size() == before
    assert out.x.shape == (3, 3, 6, 2) and out.u.shape == (3, 3, 5, 1)


@pytest.mark.parametrize("change, message", [
    (dict(reference=np.zeros((3, 6, 3))), "reference: shape"),
    (dict(reference=np.zeros((2, 6, 2))), "reference: shape"),
    (dict(reference=np.zeros((3, 1, 2))), r"K\+1 >= 2"),
    (dict(x0=np.zeros((3, 3))), "x0: shape"),
    (dict(input_dim=2), "the model has 2 inputs"),
])
def test_bad_loops_are_refused_in_one_line(pendulum, change, message):
    system, Q, x = pendulum
    predictor = control.oracle_predictor(system, Q, DT)
    if "input_dim" in change:
        predictor = dataclasses.replace(predictor, input_dim=change["input_dim"])
    with pytest.raises((ConfigError, DataError), match=message) as err:
        control.closed_loop(MPC(horizon=3), predictor, control.Plant(system, Q, DT), change.get("x0", x[:, 0]),
                            change.get("reference", x[:, :6]))
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("field, value, message", [
    ("horizon", 0, "control.horizon=0 must be an int >= 1"),
    ("u_max", 0.0, "control.u_max=0.0 must be finite and > 0"),
    ("u_max", -1.0, "control.u_max=-1.0"),
    ("effort_weight", float("nan"), "control.effort_weight=nan"),
    ("solver", "newton", "control.solver='newton'"),
    ("disturbance_gain", 1.5, "control.disturbance_gain=1.5 must be in"),
])
def test_bad_controller_settings_are_refused(field, value, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(")):
        MPC(**{field: value})
