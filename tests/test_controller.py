"""MPC for a plant of your own: the step controller and a function plant give the closed loop of
the simulated one, step for step."""

import numpy as np
import pytest

import tcblran_jax as tj
from tcblran_jax import control, systems
from tcblran_jax.data import DataError


@pytest.fixture(scope="module")
def setting():
    system = systems.make_system("pendulum")
    basis = np.linalg.qr(np.random.default_rng(0).normal(size=(6, 2)))[0]
    x0 = np.array([[0.8, 0.0], [-0.4, 0.3]])
    u_ref = np.random.default_rng(1).uniform(-0.15, 0.15, (2, 12, 1))
    reference = systems.simulate(system, x0, u_ref, 0.1)
    mpc = tj.MPC(horizon=8, u_max=0.15)
    return system, basis, x0, reference, mpc, control.oracle_predictor(system, basis, 0.1)


def _step(system):
    def step(x, u):  # a plain Python plant: one interval under a held input
        return systems.simulate(system, x, np.asarray(u)[None], 0.1, rtol=1e-9, atol=1e-11)[-1]
    return step


def test_a_function_plant_with_the_step_controller_is_the_simulated_closed_loop(setting):
    system, basis, x0, reference, mpc, oracle = setting
    simulated = tj.closed_loop(mpc, oracle, tj.Plant(system, basis, 0.1), x0, reference)
    mine = tj.closed_loop(mpc, oracle, tj.FunctionPlant(_step(system), basis), x0, reference)
    np.testing.assert_allclose(mine.u, simulated.u, atol=1e-8)
    np.testing.assert_allclose(mine.x, simulated.x, atol=1e-8)
    np.testing.assert_array_equal(mine.iterations, simulated.iterations)


def test_the_controller_keeps_its_memory_until_reset_and_holds_one_state_to_regulate(setting):
    system, basis, x0, reference, mpc, oracle = setting
    ctrl = tj.Controller(mpc, oracle)
    y = x0[0] @ basis.T
    first = ctrl.step(y, reference[0, 1:9])
    again = ctrl.step(y, reference[0, 1:9])  # the same problem, another warm start and last input
    ctrl.reset()
    np.testing.assert_array_equal(ctrl.step(y, reference[0, 1:9]), first)
    assert ctrl.plan.shape == (8, 1) and np.abs(ctrl.plan).max() <= 0.15 and not np.array_equal(again, first)
    rest = np.zeros(2)
    held = tj.Controller(mpc, oracle).step(y, rest)  # one state: regulation to it
    np.testing.assert_array_equal(held, tj.Controller(mpc, oracle).step(y, np.repeat(rest[None], 8, axis=0)))
    with pytest.raises(DataError, match="reference: shape"):
        ctrl.step(y, np.zeros((2, 3, 2)))
    with pytest.raises(tj.ConfigError, match="offset-free MPC .* pass state_basis"):
        tj.Controller(tj.MPC(horizon=8, disturbance_gain=1.0), oracle)
