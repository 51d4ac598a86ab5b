"""tcblran-jax: temporally-consistent bilinearly recurrent autoencoders for control systems."""

from tcblran_jax.config import Config, ConfigError
from tcblran_jax.data import DataError, Dataset, Scaler, simulated_dataset
from tcblran_jax.files import file_dataset, load_trajectory_file
from tcblran_jax.windows import training_windows
from tcblran_jax.evaluate import predict, trajectory_errors
from tcblran_jax.losses import LossWeights, consistency_loss, forward_loss, identity_loss, total_loss
from tcblran_jax.model import ModelSpec, decode, encode, init_params, latent_rollout, latent_step, rollout, step_matrix
from tcblran_jax.systems import SYSTEMS, ControlAffineSystem, make_system, random_control, simulate

__all__ = [
    "Config", "ConfigError", "ControlAffineSystem", "DataError", "Dataset", "LossWeights", "ModelSpec",
    "SYSTEMS", "Scaler", "consistency_loss", "decode", "encode", "file_dataset", "forward_loss",
    "identity_loss", "init_params", "latent_rollout", "latent_step", "load_trajectory_file", "make_system",
    "predict", "random_control", "rollout", "simulate", "simulated_dataset", "step_matrix", "total_loss",
    "training_windows", "trajectory_errors",
]
