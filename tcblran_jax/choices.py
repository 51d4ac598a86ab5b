"""The config's closed choices as Enums: OmegaConf refuses any other value at composition, naming
the allowed ones. (The latent step's, `model.Discretization`, lives with the model.)"""

from __future__ import annotations

import enum


class EvalICs(enum.StrEnum):
    """Where the evaluation initial conditions come from: the dataset's tail (the paper) or the fit window's."""

    dataset_tail = "dataset_tail"
    window_tail = "window_tail"


class Signal(enum.StrEnum):
    """The training inputs' waveform (`systems.random_control`): the paper's uniform levels, a random
    binary sequence of +-u_max, or a random-phase multisine."""

    uniform = "uniform"
    prbs = "prbs"
    multisine = "multisine"


class StopOn(enum.StrEnum):
    """Early stopping's score on the held-out windows: the `k_m`-step prediction error, or that
    error plus its cross-correlation with past inputs (the input-driven part counted again)."""

    prediction = "prediction"
    input_correlation = "input_correlation"


class Split(enum.StrEnum):
    test = "test"
    validation = "validation"


class Ensemble(enum.StrEnum):
    """The headline prediction: each seed, or the seeds' mean or element-wise median."""

    none = "none"
    mean = "mean"
    median = "median"


class Batching(enum.StrEnum):
    """Seeds on one device: batched by `vmap`, or one after another by `lax.map`."""

    vmap = "vmap"
    map = "map"


class Logger(enum.StrEnum):
    """Where the per-epoch metrics go: `metrics.jsonl` always, and optionally these."""

    jsonl = "jsonl"
    csv = "csv"
    tensorboard = "tensorboard"
    wandb = "wandb"


class WandbMode(enum.StrEnum):
    """How a W&B logger runs: offline (the default: files to `wandb sync` later) or online."""

    offline = "offline"
    online = "online"
