"""Systems: the diffrax simulation against an independent scipy reference, batching, controls, registry."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from tcblran_jax import systems as systems_lib
from tcblran_jax.systems import ControlAffineSystem, make_system, random_control, simulate

DT = 0.1
NUM_SAMPLES = 2200
X0 = np.array([0.8, 0.0])
U_MAX = 0.15


# ------------------------------------------------- independent right-hand sides, from docs/method.md §2


def _pendulum_rhs(t, x, u):  # theta'' + (g/l) sin(theta) = u, g = 9.8, l = 1
    return [x[1], -(9.8 / 1.0) * math.sin(x[0]) + u[0]]


def _vdp_rhs(t, x, u):  # x'' = mu (1 - x^2) x' - x + u, mu = 1
    return [x[1], 1.0 * (1.0 - x[0] ** 2) * x[1] - x[0] + u[0]]


def _duffing_rhs(t, x, u):  # x'' = -delta x' - alpha x - beta x^3 + u, alpha=-1, beta=1, delta=0.02
    return [x[1], -0.02 * x[1] - (-1.0) * x[0] - 1.0 * x[0] ** 3 + u[0]]


REFERENCE_RHS = {"pendulum": _pendulum_rhs, "vdp": _vdp_rhs, "duffing": _duffing_rhs}


def scipy_reference(rhs, x0, u, dt):
    """States `(T+1, d)`: one DOP853 solve per interval, u held constant on it."""
    x = np.asarray(x0, np.float64)
    out = [x]
    for k in range(u.shape[0]):
        uk = [float(v) for v in u[k]]
        sol = solve_ivp(rhs, (k * dt, (k + 1) * dt), x, method="DOP853", rtol=1e-10, atol=1e-12, args=(uk,))
        assert sol.success, sol.message
        x = sol.y[:, -1]
        out.append(x)
    return np.stack(out)


def _control(seed, num_steps, m, hold=1):
    return np.asarray(random_control(jax.random.key(seed), num_steps, m, u_max=U_MAX, hold=hold), np.float64)


# ------------------------------------------------- accuracy


@pytest.mark.parametrize("name", ["pendulum", "vdp", "duffing"])
def test_simulate_matches_scipy_dop853(name):
    u = _control(11, NUM_SAMPLES - 1, 1)
    assert u.shape == (NUM_SAMPLES - 1, 1)
    assert np.all(np.abs(u) <= U_MAX)
    xs = simulate(make_system(name), X0, u, DT)
    assert xs.shape == (NUM_SAMPLES, 2)
    assert xs.dtype == np.float64
    np.testing.assert_array_equal(xs[0], X0)
    ref = scipy_reference(REFERENCE_RHS[name], X0, u, DT)
    err = np.max(np.abs(xs - ref))
    assert err <= 1e-6, f"{name}: max abs error {err:.3g} against scipy DOP853"
    # a control that does nothing would not be caught by the ODE check alone: u must matter
    free = scipy_reference(REFERENCE_RHS[name], X0, np.zeros_like(u[:200]), DT)
    assert np.max(np.abs(xs[:201] - free)) > 1e-3


def test_simulate_uses_each_interval_input_in_its_own_interval():
    """A single nonzero input on interval k must leave the states up to x_k untouched."""
    u = np.zeros((40, 1))
    u[17, 0] = 0.15
    xs = simulate(make_system("pendulum"), X0, u, DT)
    free = simulate(make_system("pendulum"), X0, np.zeros_like(u), DT)
    np.testing.assert_array_equal(xs[:18], free[:18])
    assert np.max(np.abs(xs[18] - free[18])) > 1e-5
    ref = scipy_reference(_pendulum_rhs, X0, u, DT)
    assert np.max(np.abs(xs - ref)) <= 1e-8


# ------------------------------------------------- batching


def test_simulate_batched_equals_separate_calls():
    system = make_system("vdp")
    rng = np.random.default_rng(0)
    x0 = rng.uniform(-1.0, 1.0, size=(2, 3, 2))  # leading batch dims (2, 3)
    u = rng.uniform(-U_MAX, U_MAX, size=(2, 3, 25, 1))
    batched = simulate(system, x0, u, DT)
    assert batched.shape == (2, 3, 26, 2)
    for i in range(2):
        for j in range(3):
            np.testing.assert_array_equal(batched[i, j], simulate(system, x0[i, j], u[i, j], DT))
    # and the batch entries really differ (no broadcast of one trajectory)
    assert np.max(np.abs(batched[0, 0] - batched[1, 2])) > 1e-3


def test_the_blocks_are_one_scan_over_the_trajectory_and_one_program_for_every_shape():
    """`simulate` runs `BLOCK` intervals per call of one compiled program: its states are those of a
    single scan over the whole trajectory, bit for bit, and no length or batch compiles another."""
    system = make_system("duffing")
    u = _control(3, 2 * systems_lib.BLOCK + 7, 1)  # two full blocks and a padded one

    def interval(x, u_k):
        x1 = systems_lib.interval_step(system, x, u_k, DT, rtol=1e-11, atol=1e-13)
        return x1, x1

    @jax.jit
    def one_scan(x0, u):  # the whole trajectory in one program, as the simulator did before the blocks
        return jnp.concatenate([x0[None], jax.lax.scan(interval, x0, u)[1]])

    with jax.enable_x64(True):
        whole = np.asarray(one_scan(jnp.asarray(X0, jnp.float64), jnp.asarray(u)))
    compiled = systems_lib._simulate_block._cache_size()
    np.testing.assert_array_equal(simulate(system, X0, u, DT), whole)
    simulate(system, np.stack([X0, -X0]), np.stack([u[:30], u[5:35]]), DT)  # another length, a batch
    assert systems_lib._simulate_block._cache_size() - compiled <= 1


def test_simulate_rejects_bad_shapes():
    system = make_system("pendulum")
    with pytest.raises(ValueError):
        simulate(system, [0.1, 0.2, 0.3], np.zeros((5, 1)), DT)
    with pytest.raises(ValueError):
        simulate(system, X0, np.zeros((5, 2)), DT)
    with pytest.raises(ValueError):
        simulate(system, X0, np.zeros((5, 1)), 0.0)
    with pytest.raises(ValueError, match="same leading"):
        simulate(system, np.zeros((3, 2)), np.zeros((2, 5, 1)), DT)


def _blow_up_drift(x, p):
    del p
    return jnp.stack([x[1], x[0] ** 3])  # x'' = x^3: escapes to infinity in finite time


def test_a_simulation_that_fails_is_refused_in_one_line():
    system = ControlAffineSystem("blow_up", _blow_up_drift, systems_lib._second_order_input, {}, 2, 1)
    with pytest.raises(ValueError, match="the blow_up simulation failed") as err:
        simulate(system, [3.0, 0.0], np.zeros((20, 1)), DT)
    assert "\n" not in str(err.value)


# ------------------------------------------------- a two-input system defined here


def _two_input_drift(x, p):
    return jnp.stack([x[1], -p["k"] * x[0] - p["c"] * x[1]])


def _two_input_matrix(x, p):
    del p
    one, zero = jnp.ones_like(x[0]), jnp.zeros_like(x[0])
    return jnp.stack([jnp.stack([one, zero]), jnp.stack([jnp.cos(x[0]), one])])  # (2, 2)


def two_input_factory(k: float = 2.0, c: float = 0.3) -> ControlAffineSystem:
    return ControlAffineSystem("two_input", _two_input_drift, _two_input_matrix, {"k": k, "c": c}, 2, 2)


def _two_input_rhs(t, x, u, k=2.0, c=0.3):
    return [x[1] + u[0], -k * x[0] - c * x[1] + math.cos(x[0]) * u[0] + u[1]]


def test_two_input_system_matches_scipy():
    system = two_input_factory()
    g = np.asarray(system.input_matrix(jnp.array([0.3, -0.2]), dict(system.params)))
    assert g.shape == (2, 2)
    u = _control(5, 300, 2)
    assert u.shape == (300, 2)
    # the two channels are different signals
    assert np.max(np.abs(u[:, 0] - u[:, 1])) > 0.01
    xs = simulate(system, X0, u, DT)
    ref = scipy_reference(_two_input_rhs, X0, u, DT)
    assert xs.shape == (301, 2)
    assert np.max(np.abs(xs - ref)) <= 1e-6
    # the second input channel matters
    u1 = u.copy()
    u1[:, 1] = 0.0
    assert np.max(np.abs(simulate(system, X0, u1, DT) - xs)) > 1e-3


# ------------------------------------------------- controls


@pytest.mark.parametrize("hold", [1, 3, 7])
def test_random_control_holds_and_stays_in_range(hold):
    num_steps, m = 50, 2
    u = np.asarray(random_control(jax.random.key(3), num_steps, m, u_max=U_MAX, hold=hold))
    assert u.shape == (num_steps, m)
    assert np.all(u >= -U_MAX) and np.all(u <= U_MAX)
    for start in range(0, num_steps, hold):
        block = u[start : start + hold]
        np.testing.assert_array_equal(block, np.broadcast_to(block[0], block.shape))
    levels = u[::hold]
    # consecutive levels differ (a fresh draw per hold), and the values spread over the range
    assert np.all(np.abs(np.diff(levels, axis=0)) > 0)
    assert levels.min() < -0.05 and levels.max() > 0.05


def test_random_control_range_statistics():
    u = np.asarray(random_control(jax.random.key(4), 20000, 1, u_max=U_MAX))
    assert np.all(np.abs(u) <= U_MAX)
    assert abs(u.mean()) < 0.005
    np.testing.assert_allclose(u.var(), (2 * U_MAX) ** 2 / 12, rtol=0.05)  # uniform variance
    assert u.min() < -0.149 and u.max() > 0.149


def test_random_control_rejects_bad_hold():
    with pytest.raises(ValueError):
        random_control(jax.random.key(0), 10, 1, u_max=U_MAX, hold=0)


# ------------------------------------------------- registry


def my_factory(gain: float = 1.0) -> ControlAffineSystem:
    def drift(x, p):
        return jnp.stack([x[1], -p["gain"] * x[0]])

    return ControlAffineSystem("my_oscillator", drift, systems_lib._second_order_input, {"gain": gain}, 2, 1)


def not_a_system():
    return "not a system"


def test_make_system_unknown_name_raises():
    with pytest.raises(ValueError, match="nosuchsystem"):
        make_system("nosuchsystem")


def test_make_system_bad_params_raise():
    with pytest.raises(ValueError, match="pendulum"):
        make_system("pendulum", {"mass": 3.0})


def test_make_system_builtin_params():
    system = make_system("duffing", {"delta": 0.5})
    p = dict(system.params)
    assert p == {"alpha": -1.0, "beta": 1.0, "delta": 0.5}
    assert dict(make_system("pendulum").params) == {"g": 9.8, "l": 1.0}
    assert dict(make_system("vdp").params) == {"mu": 1.0}


def test_make_system_imports_target_factory():
    target = f"{__name__}.my_factory"
    system = make_system("ignored", {"gain": 4.0}, target=target)
    assert isinstance(system, ControlAffineSystem)
    assert system.name == "my_oscillator"
    assert dict(system.params) == {"gain": 4.0}
    # the imported factory's dynamics are used: harmonic oscillator x'' = -4 x, exact solution
    xs = simulate(system, [1.0, 0.0], np.zeros((10, 1)), DT)
    t = DT * np.arange(11)
    np.testing.assert_allclose(xs[:, 0], np.cos(2.0 * t), atol=1e-9)
    np.testing.assert_allclose(xs[:, 1], -2.0 * np.sin(2.0 * t), atol=1e-9)


def test_make_system_bad_target_raises():
    with pytest.raises(ValueError, match="cannot be imported"):
        make_system("x", target=f"{__name__}.no_such_factory")
    with pytest.raises(ValueError, match="cannot be imported"):
        make_system("x", target="no_such_module_xyz.factory")
    with pytest.raises(ValueError, match="ControlAffineSystem"):
        make_system("x", target=f"{__name__}.not_a_system")
