"""Typed configuration: dataclass schemas for Hydra, Enum choices, and the checks run before any compute.

Each model and loss field is named as in `model.ModelSpec` and `losses.LossWeights`, whose
defaults it takes, so `run.model_spec` and `run.loss_weights` build those by name. How a process
runs (resume, paths, logging, checkpoint cadence, devices, batching) lives in `RunConfig`,
outside the recorded config and its fingerprint.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import field
from typing import Any, Optional

from omegaconf import DictConfig, OmegaConf

from tcblran_jax import limits, pieces
from tcblran_jax.choices import Batching, Ensemble, EvalICs, Logger, Signal, Split, StopOn, WandbMode
from tcblran_jax.losses import LossWeights
from tcblran_jax.model import Discretization, ModelSpec
from tcblran_jax.peers import PEERS
from tcblran_jax.systems import SYSTEMS


class ConfigError(ValueError):
    """A configuration that cannot run, naming the field and what is allowed."""


def _default(cls, name: str):
    return cls.__dataclass_fields__[name].default


@dataclasses.dataclass
class SystemConfig:
    name: str = "pendulum"
    _target_: Optional[str] = None  # "module.factory" returning a ControlAffineSystem: hydra.utils.instantiate
    params: dict[str, Any] = field(default_factory=dict)  # the built-in system's, or _target_'s, keyword arguments
    dt: float = 0.1
    num_samples: int = 2200
    x0: list[float] = field(default_factory=lambda: [0.8, 0.0])
    u_max: float = 0.15
    hold: int = 1  # intervals each input level is held, every input's (the test references' too)
    signal: Signal = Signal.uniform  # the training inputs' waveform: uniform (the paper), prbs or multisine
    n_train: Optional[int] = 32  # from_file: None uses the whole file
    lift_dim: int = 64


@dataclasses.dataclass
class NoiseConfig:
    name: str = "clean"
    snr_db: Optional[float] = None  # None: clean


@dataclasses.dataclass
class DataConfig:
    seed: int = 0
    path: Optional[str] = None  # system=from_file
    per_channel_scaling: bool = False
    num_eval: int = 30
    eval_steps: int = 250  # states per evaluation trajectory, x_0 ... x_{K-1}
    eval_ics: EvalICs = EvalICs.dataset_tail
    split: Split = Split.test
    train_trajectories: int = 1  # simulated systems: more training trajectories from random initial states


def _piece(name: str) -> dict:
    """The paper's piece `name` as a config node: its `_target_` alone (its options at their
    defaults), so that a node naming another piece merged over it keeps no option of this one."""
    return {"_target_": pieces.target_of(pieces.DEFAULTS[name])}


@dataclasses.dataclass
class ModelConfig:
    name: str = "tcblran"
    latent_dim: int = _default(ModelSpec, "latent_dim")
    hidden: int = _default(ModelSpec, "hidden")
    depth: int = _default(ModelSpec, "depth")  # hidden layers per encoder / decoder
    discretization: Discretization = _default(ModelSpec, "discretization")
    a_scale: float = _default(ModelSpec, "a_scale")
    b_init_std: float = _default(ModelSpec, "b_init_std")
    k_m: int = _default(LossWeights, "k_m")
    k_tm: int = _default(LossWeights, "k_tm")
    gamma_id: float = _default(LossWeights, "gamma_id")
    gamma_fwd: float = _default(LossWeights, "gamma_fwd")
    gamma_tc: float = _default(LossWeights, "gamma_tc")
    gamma_stab: float = _default(LossWeights, "gamma_stab")  # latent stability penalty weight (0: off, the paper)
    gamma_ed: float = _default(LossWeights, "gamma_ed")  # encode-decode consistency weight (0: off, the paper)
    stab_radius: float = _default(LossWeights, "stab_radius")  # penalise ||A~ + B~ u||_2 above this
    tc_start_epoch: int = 0
    reencode_every: Optional[int] = None  # prediction: decode and re-encode every r steps (None: never, the paper)
    ensemble: Ensemble = Ensemble.none
    # The model's pieces (tcblran_jax.pieces; docs/extending.md), each {_target_: CLASS, option: value, ...}:
    lift: dict[str, Any] = field(default_factory=lambda: _piece("lift"))  # what the latent contains
    readout: dict[str, Any] = field(default_factory=lambda: _piece("readout"))  # the measurement from the latent
    operator: dict[str, Any] = field(default_factory=lambda: _piece("operator"))  # how A~, B~_i are obtained
    terms: dict[str, Any] = field(default_factory=dict)  # extra loss terms: NAME -> {_target_: CLASS, weight: w, ...}


@dataclasses.dataclass
class TrainConfig:
    seeds: int = 10
    seed: int = 0  # model seeds are derived from this root
    epochs: int = 600
    steps: Optional[int] = None  # training length in optimiser steps; overrides epochs when set
    batch_size: int = 32
    lr: float = 0.01
    lr_decay: float = 0.5
    decay_epochs: list[int] = field(default_factory=lambda: [30, 100, 200, 400])
    weight_decay: float = 0.1
    grad_clip: float = 0.05
    ema_decay: float = 0.0  # evaluate a moving average of the parameters with this decay per step (0: off, the paper)
    early_stopping: bool = False  # keep the epoch of lowest validation error on held-out trajectories (docs/method.md)
    stop_on: StopOn = StopOn.prediction  # early stopping's score: prediction, or input_correlation (docs/method.md)
    data_budget_mb: Optional[float] = None  # device MB for the training data; over it, stream episodes (docs/usage.md)
    optimizer: dict[str, Any] = field(default_factory=lambda: _piece("optimizer"))  # tcblran_jax.pieces.optimizers


@dataclasses.dataclass
class RunConfig:
    """How this process runs: nothing here changes the numbers."""

    resume: bool = False  # continue from the folder's checkpoints
    overwrite: bool = False  # replace what an earlier run left in the folder (a finished run too)
    extend: bool = False  # continue a finished (or cut) run of this config trained shorter (train.epochs/steps)
    debug: bool = False  # tracebacks instead of one-line errors
    log_every: int = 50  # epochs per compiled chunk, metrics line and log line
    checkpoint_every: int = 100  # epochs between checkpoints (the last epoch always gets one)
    checkpoint_min_s: float = 10.0  # ... but none sooner than this many seconds after the previous one
    devices: Optional[int] = None  # None: every local device that divides the seed count
    batching: Optional[Batching] = None  # None: devices.default_batching
    loggers: list[Logger] = field(default_factory=lambda: [Logger.jsonl])  # e.g. +logger=tensorboard
    wandb_mode: WandbMode = WandbMode.offline  # +logger=wandb: offline (wandb sync later) or online


@dataclasses.dataclass
class Config:
    system: SystemConfig = field(default_factory=SystemConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    run: RunConfig = field(default_factory=RunConfig)
    experiment: Optional[str] = None  # the named study variant (conf/experiment/NAME.yaml) the run belongs to
    table: dict[str, Any] = field(default_factory=dict)  # the Table I column that was applied
    peers: list[str] = field(default_factory=lambda: list(PEERS))  # the classical peers to fit and score


def noise_label(snr_db: float | None) -> str:
    """What a run's noise is, for folder names: `clean`, or the SNR as `20db`, `10db`, `2.5db`."""
    return "clean" if snr_db is None else f"{snr_db:g}db"


def same_named(cls, source, **given):
    """`cls(**given)` with every other field of the dataclass `cls` read from the same-named
    attribute of `source` (a config section): the schema maps onto the core's classes by name."""
    names = [f.name for f in dataclasses.fields(cls) if f.name not in given]
    return cls(**{name: getattr(source, name) for name in names}, **given)


def register() -> None:
    """Register the schema (so `conf/config.yaml` composes onto it) and `noise_label`."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="schema", node=Config)
    OmegaConf.register_new_resolver("noise_label", noise_label, replace=True)


def to_config(cfg: DictConfig | Config | dict) -> Config:
    """A typed `Config` from a Hydra/OmegaConf config; a misspelt key, a wrong type or an unknown
    choice fails here."""
    if isinstance(cfg, Config):
        return cfg
    container = OmegaConf.to_container(cfg, resolve=False) if isinstance(cfg, DictConfig) else cfg
    unknown = _unknown_keys(container, Config)
    if unknown:  # Hydra's `+key=value` adds keys that merging onto the schema would silently drop
        raise ConfigError(f"unknown config key(s) {unknown}; see the schema in tcblran_jax/config.py")
    try:
        merged = OmegaConf.merge(OmegaConf.structured(Config), cfg)
        return OmegaConf.to_object(merged)  # resolves interpolations: a bad one fails here
    except Exception as err:  # omegaconf's own errors name the key
        raise ConfigError(f"invalid configuration: {one_line(err)}") from None


def one_line(err: BaseException | str) -> str:
    """An error's message on one line (omegaconf's span several)."""
    return "; ".join(line.strip() for line in str(err).splitlines() if line.strip())


def from_record(record) -> Config:
    """A config a run recorded (results.json, a checkpoint's metadata), read as untrusted data.

    A run records resolved, plain values, so an OmegaConf interpolation in one (`${oc.env:...}`,
    which reading would resolve: an environment variable, a resolver) is refused before anything
    is resolved, as is anything `to_config` refuses.
    """
    if not isinstance(record, dict):
        raise ConfigError(f"the recorded config is a {type(record).__name__}, not a mapping")
    found = _interpolations(record)
    if found:
        raise ConfigError(f"the recorded config holds an interpolation at {found[0]}; a run records plain values "
                          "(is the run folder crafted?)")
    return to_config(record)


def _interpolations(node, prefix: str = "") -> list[str]:
    """Dotted names of the strings (keys too) under a nested mapping that OmegaConf would resolve."""
    if isinstance(node, dict):
        return [k for key, v in node.items()
                for k in ([f"{prefix}{key}"] if "${" in str(key) else []) + _interpolations(v, f"{prefix}{key}.")]
    if isinstance(node, (list, tuple)):
        return [k for i, v in enumerate(node) for k in _interpolations(v, f"{prefix}{i}.")]
    return [prefix[:-1]] if isinstance(node, str) and "${" in node else []


def _unknown_keys(node, schema, prefix: str = "") -> list[str]:
    """Dotted keys of a nested mapping that the dataclass `schema` does not have."""
    if not isinstance(node, dict):
        return []
    fields = {f.name: f for f in dataclasses.fields(schema)}
    unknown = []
    for key, value in node.items():
        field_ = fields.get(key)
        if field_ is None:
            unknown.append(prefix + str(key))
        elif dataclasses.is_dataclass(field_.default_factory if field_.default_factory is not dataclasses.MISSING else None):
            unknown += _unknown_keys(value, field_.default_factory, f"{prefix}{key}.")
    return unknown


def recorded(cfg: Config) -> dict:
    """The config as recorded with results: everything but `run` (choices as plain strings)."""
    d = OmegaConf.to_container(OmegaConf.structured(cfg), resolve=True, enum_to_str=True)
    d.pop("run")
    return d


def _need(ok: bool, message: str) -> None:
    if not ok:
        raise ConfigError(message)


def _validate_system(cfg: Config) -> None:
    s, d = cfg.system, cfg.data
    if s.name == "from_file":
        _need(bool(d.path), "system=from_file needs data.path=FILE.npz (or a folder of .npz files)")
        _need(d.train_trajectories == 1,
              "data.train_trajectories > 1 needs a simulated system: system=from_file trains on the episodes of "
              "its file (y (E, T, n) with u (E, T-1, m), or y_0, u_0, y_1, u_1, ...)")
        return
    _need(s.name in SYSTEMS or bool(s._target_),
          f"system.name={s.name!r}; allowed: {sorted(SYSTEMS) + ['from_file']} or a system._target_")
    _need(s.n_train is not None and 2 <= s.n_train <= s.num_samples,
          f"system.n_train={s.n_train} must lie in [2, system.num_samples={s.num_samples}]")
    _need(s.dt > 0, f"system.dt={s.dt} must be > 0")
    _need(s.u_max >= 0, f"system.u_max={s.u_max} must be >= 0")
    _need(s.hold >= 1, f"system.hold={s.hold} must be >= 1")
    _need(s.lift_dim >= len(s.x0), f"system.lift_dim={s.lift_dim} must be >= the state dimension {len(s.x0)}")
    _need(1 <= d.num_eval <= s.num_samples, f"data.num_eval={d.num_eval} must lie in [1, {s.num_samples}]")


def _validate_model(m: ModelConfig) -> None:
    _need(m.latent_dim >= 1 and m.hidden >= 1 and m.depth >= 0,
          "model.latent_dim, model.hidden must be >= 1 and model.depth >= 0")
    _need(m.k_m >= 1, f"model.k_m={m.k_m} must be >= 1")
    _need(m.k_tm >= 1, f"model.k_tm={m.k_tm} must be >= 1 (1 switches the consistency term off)")
    for g in ("gamma_id", "gamma_fwd", "gamma_tc"):
        _need(getattr(m, g) >= 0, f"model.{g}={getattr(m, g)} must be >= 0")
    _need(m.gamma_stab >= 0 and m.stab_radius > 0, "model.gamma_stab must be >= 0 and model.stab_radius > 0")
    _need(m.gamma_ed >= 0, f"model.gamma_ed={m.gamma_ed} must be >= 0")
    _need(m.reencode_every is None or m.reencode_every >= 1,
          f"model.reencode_every={m.reencode_every} must be >= 1 or null (never)")


def _validate_train(t: TrainConfig) -> None:
    _need(t.seeds >= 1, f"train.seeds={t.seeds} must be >= 1")
    _need(t.epochs >= 1, f"train.epochs={t.epochs} must be >= 1")
    _need(t.steps is None or t.steps >= 1, f"train.steps={t.steps} must be >= 1 or null")
    _need(t.lr > 0, f"train.lr={t.lr} must be > 0")
    _need(t.lr_decay > 0, f"train.lr_decay={t.lr_decay} must be > 0")
    _need(t.weight_decay >= 0, f"train.weight_decay={t.weight_decay} must be >= 0")
    _need(t.grad_clip > 0, f"train.grad_clip={t.grad_clip} must be > 0")
    _need(0 <= t.ema_decay < 1, f"train.ema_decay={t.ema_decay} must be in [0, 1)")
    _need(t.batch_size >= 1, f"train.batch_size={t.batch_size} must be >= 1")
    _need(t.data_budget_mb is None or t.data_budget_mb > 0, f"train.data_budget_mb={t.data_budget_mb} must be > 0 or null")
    _need(t.early_stopping or t.stop_on == StopOn.prediction,
          f"train.stop_on={t.stop_on} is early stopping's score: set train.early_stopping=true, or leave stop_on")
    _need(list(t.decay_epochs) == sorted(set(t.decay_epochs)),
          f"train.decay_epochs={list(t.decay_epochs)} must be strictly increasing")
    _need(all(e >= 0 for e in t.decay_epochs), f"train.decay_epochs={list(t.decay_epochs)} must be >= 0")


def _validate_run(r: RunConfig) -> None:
    _need(r.log_every >= 1, f"run.log_every={r.log_every} must be >= 1")
    _need(r.checkpoint_every >= 1, f"run.checkpoint_every={r.checkpoint_every} must be >= 1")
    _need(r.checkpoint_min_s >= 0, f"run.checkpoint_min_s={r.checkpoint_min_s} must be >= 0")
    _need(not ((r.resume or r.extend) and r.overwrite), "run.resume/run.extend and run.overwrite=true exclude each other")
    _need(r.devices is None or r.devices >= 1, f"run.devices={r.devices} must be >= 1 or null")


def validate(cfg: Config) -> Config:
    """Semantic checks, run before any data is simulated or any model compiled."""
    bad = _non_finite(cfg)
    _need(not bad, f"{', '.join(bad)} must be finite (got NaN or inf)")
    _validate_system(cfg)
    _validate_model(cfg.model)
    _validate_train(cfg.train)
    _validate_run(cfg.run)
    d = cfg.data
    _need(d.eval_steps >= 2, f"data.eval_steps={d.eval_steps} must be >= 2")
    _need(d.train_trajectories >= 1, f"data.train_trajectories={d.train_trajectories} must be >= 1")
    unknown_peers = sorted(set(cfg.peers) - set(PEERS))
    _need(not unknown_peers, f"peers={unknown_peers} unknown; allowed: {sorted(PEERS)}")
    snr = cfg.noise.snr_db
    _need(snr is None or -MAX_SNR_DB <= snr <= MAX_SNR_DB, f"noise.snr_db={snr} must lie in [-{MAX_SNR_DB}, {MAX_SNR_DB}] dB or be null")
    if cfg.system.name != "from_file" or cfg.system.n_train is not None:
        check_window(cfg, cfg.system.n_train, f"the training window system.n_train={cfg.system.n_train}")
    _validate_sizes(cfg)
    return cfg


def _validate_sizes(cfg: Config) -> None:
    """Refuse sizes beyond `limits`' caps, and a run whose arrays cannot fit the memory budget."""
    m, d = cfg.model, cfg.data
    limits.check_cap("model.depth", m.depth, limits.MAX_DEPTH, "hidden layers", ConfigError)
    limits.check_cap("model.latent_dim", m.latent_dim, limits.MAX_LATENT_DIM, "latent states", ConfigError)
    limits.check_cap("data.eval_steps", d.eval_steps, limits.MAX_SAMPLES, "samples", ConfigError)
    if cfg.system.name != "from_file":
        limits.check_cap("system.num_samples", cfg.system.num_samples, limits.MAX_SAMPLES, "samples", ConfigError)
    limits.check_memory(_training_parts(cfg) + _data_parts(cfg), "this run", ConfigError)


def _channels(cfg: Config) -> int:
    """The observations' channels: the lift's, or at least 1 for a file (known once it is read)."""
    return 1 if cfg.system.name == "from_file" else cfg.system.lift_dim


def _training_parts(cfg: Config) -> list[limits.Part]:
    """The seeds' weights and optimiser state, a training step's activations (one input assumed:
    the system's own count is known once it is built)."""
    m, t, n = cfg.model, cfg.train, _channels(cfg)
    horizon = max(m.k_m, m.k_tm)
    params = limits.model_params(n, 1, m.latent_dim, m.hidden, m.depth)
    net = f"model.hidden={m.hidden}, model.depth={m.depth}, model.latent_dim={m.latent_dim}"
    return [
        limits.Part(f"the weights and AdamW state of train.seeds={t.seeds} networks ({net}; {params} parameters each)",
                    limits.training_state_bytes(params, t.seeds, t.ema_decay > 0),
                    "lower model.hidden, model.depth, model.latent_dim or train.seeds"),
        limits.Part(f"a training step's activations (train.seeds={t.seeds} x train.batch_size={t.batch_size} x "
                    f"horizon {horizon}; {net})",
                    limits.activation_bytes(t.seeds, t.batch_size, m.k_m, horizon, m.hidden, m.depth, m.latent_dim),
                    "lower train.batch_size, model.hidden or model.k_m / model.k_tm"),
    ]


def _data_parts(cfg: Config) -> list[limits.Part]:
    """The training data (where `system.n_train` gives its length) and, for a simulated system,
    its trajectories and the evaluation set with every seed's predictions."""
    s, d, m, t, n = cfg.system, cfg.data, cfg.model, cfg.train, _channels(cfg)
    parts = []
    if s.n_train is not None:
        parts.append(limits.Part(
            f"the training data (data.train_trajectories={d.train_trajectories} x system.n_train={s.n_train} x "
            f"{n} channels)",
            limits.series_bytes(d.train_trajectories * s.n_train, n, 1),
            "lower system.n_train or data.train_trajectories"))
    if s.name == "from_file":
        return parts
    state_dim, extra = len(s.x0), d.train_trajectories - 1
    simulated = (limits.simulation_bytes(s.num_samples, state_dim, 1, s.lift_dim)
                 + extra * limits.simulation_bytes(s.n_train, state_dim, 1, s.lift_dim))
    return parts + [
        limits.Part(f"the simulated data (system.num_samples={s.num_samples} x system.lift_dim={s.lift_dim}, "
                    f"data.train_trajectories={d.train_trajectories})", simulated,
                    "lower system.num_samples or system.lift_dim"),
        limits.Part(f"the evaluation set and its predictions (train.seeds={t.seeds} x data.num_eval={d.num_eval} x "
                    f"data.eval_steps={d.eval_steps} x {n} channels)",
                    limits.evaluation_bytes(t.seeds, d.num_eval, d.eval_steps, n, m.latent_dim, m.hidden),
                    "lower data.eval_steps, data.num_eval or train.seeds"),
    ]


MAX_SNR_DB = 1000.0  # 10**(snr/10) stays inside float64 (beyond ~3080 dB it overflows)


def _non_finite(node, prefix: str = "") -> list[str]:
    """Dotted names of the float values (in lists too) of a config that are NaN or infinite."""
    if dataclasses.is_dataclass(node):
        return [k for f in dataclasses.fields(node) for k in _non_finite(getattr(node, f.name), f"{prefix}{f.name}.")]
    if isinstance(node, dict):
        return [k for key, v in node.items() for k in _non_finite(v, f"{prefix}{key}.")]
    if isinstance(node, (list, tuple)):
        return [k for i, v in enumerate(node) for k in _non_finite(v, f"{prefix}{i}.")]
    return [prefix[:-1]] if isinstance(node, float) and not math.isfinite(node) else []


def check_window(cfg: Config, n_train: int, window: str) -> None:
    """The batch and the loss horizon fit a training window of `n_train` samples (`window` names it:
    the configured one before simulation, the data's for a file)."""
    batch, horizon = cfg.train.batch_size, max(cfg.model.k_m, cfg.model.k_tm)
    if batch > n_train:
        raise ConfigError(f"train.batch_size={batch} exceeds {window}")
    if horizon >= n_train:
        raise ConfigError(f"model.k_m/k_tm horizon {horizon} must be < {window}")
    if cfg.model.k_tm > batch:
        raise ConfigError(f"model.k_tm={cfg.model.k_tm} must be <= train.batch_size={batch}")
