"""tcblran-jax: temporally-consistent bilinearly recurrent autoencoders for control systems."""

from importlib import metadata as _metadata
import typing as _typing

try:
    __version__ = _metadata.version("tcblran-jax")
except _metadata.PackageNotFoundError:  # imported from a source tree that was never installed
    __version__ = "0+unknown"

from tcblran_jax.config import Config, ConfigError
from tcblran_jax.data import DataError, Dataset, Scaler, simulated_dataset
from tcblran_jax.episodes import file_dataset
from tcblran_jax.files import load_trajectory_file
from tcblran_jax.windows import training_windows
from tcblran_jax.evaluate import predict, trajectory_errors
from tcblran_jax.learned import LearnedModel
from tcblran_jax.loading import load_run
from tcblran_jax.export import export_jax, export_npz, load_model
from tcblran_jax.losses import LossWeights, consistency_loss, forward_loss, identity_loss, total_loss
from tcblran_jax.model import ModelSpec, decode, encode, init_params, latent_rollout, latent_step, rollout, step_matrix
from tcblran_jax.systems import SYSTEMS, ControlAffineSystem, make_system, random_control, simulate

if _typing.TYPE_CHECKING:  # what a type checker reads; at run time `__getattr__` imports them
    from tcblran_jax import control
    from tcblran_jax.control import MPC, Controller, FunctionPlant, Plant, closed_loop, plan

_CONTROL = ("MPC", "Controller", "FunctionPlant", "Plant", "closed_loop", "plan")


def __getattr__(name: str):
    """`control` and its names, imported on first use (PEP 562): the MPC's solvers (qpax,
    optimistix) take half a second that a run, and a refused command, do not need."""
    if name == "control" or name in _CONTROL:
        import importlib

        control = importlib.import_module("tcblran_jax.control")
        return control if name == "control" else getattr(control, name)
    raise AttributeError(f"module 'tcblran_jax' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


__all__ = [
    "MPC", "Controller", "FunctionPlant", "Plant", "closed_loop", "control", "plan",
    "Config", "ConfigError", "ControlAffineSystem", "DataError", "Dataset", "LearnedModel", "LossWeights",
    "ModelSpec", "SYSTEMS", "Scaler", "consistency_loss", "decode", "encode", "export_jax", "export_npz",
    "file_dataset", "forward_loss", "identity_loss", "init_params", "latent_rollout", "latent_step", "load_model",
    "load_run", "load_trajectory_file", "make_system", "predict", "random_control", "rollout", "simulate",
    "simulated_dataset", "step_matrix", "total_loss", "training_windows", "trajectory_errors",
]
