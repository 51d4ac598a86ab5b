"""Typed configuration: dataclass schemas for Hydra and the checks run before any compute."""

from __future__ import annotations

import dataclasses
from dataclasses import field
from typing import Any, Optional

from omegaconf import DictConfig, OmegaConf


class ConfigError(ValueError):
    """A configuration that cannot run, naming the field and what is allowed."""


@dataclasses.dataclass
class SystemConfig:
    name: str = "pendulum"
    _target_: Optional[str] = None  # "module.factory" returning a ControlAffineSystem
    params: dict[str, float] = field(default_factory=dict)
    dt: float = 0.1
    num_samples: int = 2200
    x0: list[float] = field(default_factory=lambda: [0.8, 0.0])
    u_max: float = 0.15
    hold: int = 1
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
    eval_ics: str = "dataset_tail"  # or "window_tail"
    split: str = "test"  # or "validation"
    train_trajectories: int = 1  # simulated systems: more training trajectories from random initial states


@dataclasses.dataclass
class ModelConfig:
    name: str = "tcblran"
    latent_dim: int = 12
    hidden: int = 128
    depth: int = 2  # hidden layers per encoder / decoder
    discretization: str = "euler"  # or "expm"
    a_scale: float = 0.99
    b_init_std: float = 0.01
    k_m: int = 12
    k_tm: int = 2
    gamma_id: float = 1.0
    gamma_fwd: float = 1.0
    gamma_tc: float = 2.0
    tc_start_epoch: int = 0
    reencode_every: int = 0  # evaluation/prediction: decode and re-encode every r steps (0: never, the paper)
    ensemble: str = "none"  # headline prediction: each seed ("none"), or the seeds' "mean" or "median"
    gamma_stab: float = 0.0  # latent stability penalty weight (0: off, the paper)
    stab_radius: float = 1.0  # penalise spectral norms of A~ + B~ u above this, u over the input range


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
    checkpoint_every: int = 100  # epochs per compiled chunk and per checkpoint
    resume: bool = False
    devices: Optional[int] = None  # None: every local device that divides the seed count
    batching: Optional[str] = None  # seeds on a device: "vmap" or "map" (one by one); None: train.default_batching
    log_every: int = 50


@dataclasses.dataclass
class Config:
    system: SystemConfig = field(default_factory=SystemConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    table: dict[str, Any] = field(default_factory=dict)  # the Table I column that was applied
    peers: list[str] = field(default_factory=lambda: [
        "dmdc", "edmdc", "bilinear_edmd", "edmdc_relift", "bilinear_edmd_relift", "persistence"])
    out_dir: Optional[str] = None  # None: the Hydra run directory
    debug: bool = False


def register() -> None:
    """Register the schema so that `conf/config.yaml` composes onto it."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="schema", node=Config)


def to_config(cfg: DictConfig | Config | dict) -> Config:
    """A typed `Config` from a Hydra/OmegaConf config; a misspelt key or a wrong type fails here."""
    if isinstance(cfg, Config):
        return cfg
    try:
        merged = OmegaConf.merge(OmegaConf.structured(Config), cfg)
    except Exception as err:  # omegaconf's own errors name the key
        raise ConfigError(f"invalid configuration: {err}") from None
    return OmegaConf.to_object(merged)


_CHOICES = {
    "model.discretization": ("euler", "expm"),
    "data.eval_ics": ("dataset_tail", "window_tail"),
    "data.split": ("test", "validation"),
    "train.batching": (None, "vmap", "map"),
    "model.ensemble": ("none", "mean", "median"),
}


def _get(cfg: Config, dotted: str):
    obj = cfg
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj


def validate(cfg: Config) -> Config:
    """Semantic checks, run before any data is simulated or any model compiled."""
    from tcblran_jax.systems import SYSTEMS

    s, m, t, d = cfg.system, cfg.model, cfg.train, cfg.data

    def need(ok: bool, msg: str):
        if not ok:
            raise ConfigError(msg)

    for key, allowed in _CHOICES.items():
        need(_get(cfg, key) in allowed, f"{key}={_get(cfg, key)!r}; allowed: {list(allowed)}")
    if s.name == "from_file":
        need(bool(d.path), "system=from_file needs data.path=FILE.npz")
    else:
        need(s.name in SYSTEMS or bool(s._target_), f"system.name={s.name!r}; allowed: {sorted(SYSTEMS) + ['from_file']} or a system._target_")
        need(s.n_train is not None and 2 <= s.n_train <= s.num_samples,
             f"system.n_train={s.n_train} must lie in [2, system.num_samples={s.num_samples}]")
        need(s.dt > 0, f"system.dt={s.dt} must be > 0")
        need(s.u_max >= 0, f"system.u_max={s.u_max} must be >= 0")
        need(s.hold >= 1, f"system.hold={s.hold} must be >= 1")
        need(s.lift_dim >= len(s.x0), f"system.lift_dim={s.lift_dim} must be >= the state dimension {len(s.x0)}")
        need(d.num_eval >= 1 and d.num_eval <= s.num_samples, f"data.num_eval={d.num_eval} must lie in [1, {s.num_samples}]")
    need(d.eval_steps >= 2, f"data.eval_steps={d.eval_steps} must be >= 2")
    need(d.train_trajectories >= 1, f"data.train_trajectories={d.train_trajectories} must be >= 1")
    need(d.train_trajectories == 1 or s.name != "from_file",
         "data.train_trajectories > 1 needs a simulated system (system=from_file reads one trajectory)")
    need(t.epochs >= 1, f"train.epochs={t.epochs} must be >= 1")
    need(t.steps is None or t.steps >= 1, f"train.steps={t.steps} must be >= 1 or null")
    need(m.reencode_every >= 0, f"model.reencode_every={m.reencode_every} must be >= 0 (0: never)")
    need(m.gamma_stab >= 0 and m.stab_radius > 0, "model.gamma_stab must be >= 0 and model.stab_radius > 0")
    need(t.seeds >= 1, f"train.seeds={t.seeds} must be >= 1")
    need(t.lr > 0, f"train.lr={t.lr} must be > 0")
    need(0 < t.lr_decay, f"train.lr_decay={t.lr_decay} must be > 0")
    need(t.weight_decay >= 0, f"train.weight_decay={t.weight_decay} must be >= 0")
    need(t.grad_clip > 0, f"train.grad_clip={t.grad_clip} must be > 0")
    need(t.batch_size >= 1, f"train.batch_size={t.batch_size} must be >= 1")
    need(t.checkpoint_every >= 1, f"train.checkpoint_every={t.checkpoint_every} must be >= 1")
    need(list(t.decay_epochs) == sorted(t.decay_epochs) and len(set(t.decay_epochs)) == len(t.decay_epochs),
         f"train.decay_epochs={list(t.decay_epochs)} must be strictly increasing")
    need(all(e >= 0 for e in t.decay_epochs), f"train.decay_epochs={list(t.decay_epochs)} must be >= 0")
    need(t.devices is None or t.devices >= 1, f"train.devices={t.devices} must be >= 1 or null")
    need(m.latent_dim >= 1 and m.hidden >= 1 and m.depth >= 0, "model.latent_dim, model.hidden must be >= 1 and model.depth >= 0")
    need(m.k_m >= 1, f"model.k_m={m.k_m} must be >= 1")
    need(m.k_tm >= 1, f"model.k_tm={m.k_tm} must be >= 1 (1 switches the consistency term off)")
    for g in ("gamma_id", "gamma_fwd", "gamma_tc"):
        need(getattr(m, g) >= 0, f"model.{g}={getattr(m, g)} must be >= 0")
    from tcblran_jax.baselines import PEERS

    unknown_peers = sorted(set(cfg.peers) - set(PEERS))
    need(not unknown_peers, f"peers={unknown_peers} unknown; allowed: {sorted(PEERS)}")
    need(cfg.noise.snr_db is None or cfg.noise.snr_db == cfg.noise.snr_db, "noise.snr_db must be a number or null")
    if s.name != "from_file" or s.n_train is not None:
        check_window(cfg, s.n_train, f"the training window system.n_train={s.n_train}")
        need(m.k_tm <= t.batch_size, f"model.k_tm={m.k_tm} must be <= train.batch_size={t.batch_size}")
    return cfg


def check_window(cfg: Config, n_train: int, window: str) -> None:
    """The batch and the loss horizon fit a training window of `n_train` samples (`window` names it:
    the configured one before simulation, the data's for a file)."""
    batch, horizon = cfg.train.batch_size, max(cfg.model.k_m, cfg.model.k_tm)
    if batch > n_train:
        raise ConfigError(f"train.batch_size={batch} exceeds {window}")
    if horizon >= n_train:
        raise ConfigError(f"model.k_m/k_tm horizon {horizon} must be < {window}")
