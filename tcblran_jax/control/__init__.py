"""Model-predictive control with a learned (or classical, or true) predictor, closed loop on a plant."""

from tcblran_jax.control.controller import Controller, FunctionPlant
from tcblran_jax.control.loop import ClosedLoop, Plant, closed_loop, free_response
from tcblran_jax.control.mpc import MPC, Solver, plan
from tcblran_jax.control.predictors import Predictor, learned_predictor, oracle_predictor, peer_predictor
from tcblran_jax.control.tasks import Task, reference, rest_state, task_errors

__all__ = [
    "MPC", "ClosedLoop", "Controller", "FunctionPlant", "Plant", "Predictor", "Solver", "Task", "closed_loop", "free_response", "learned_predictor",
    "oracle_predictor", "peer_predictor", "plan", "reference", "rest_state", "task_errors",
]
