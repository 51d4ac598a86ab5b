"""The benchmark's settings and plan: what is measured, composed as `experiments.run` composes it."""

from __future__ import annotations

import dataclasses
import os

import jax

from experiments import CONF_DIR
from tcblran_bench.instruments import timed
from tcblran_jax import config as config_lib
from tcblran_jax import data as data_lib
from tcblran_jax import run as run_lib
from tcblran_jax import train as train_lib

REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), os.pardir))
SETTINGS = {  # the paper settings whose step time is measured
    "pendulum": ("system=pendulum", "noise=clean", "model=tcblran"),
    "vdp": ("system=vdp", "noise=clean", "model=tcblran"),
}


@dataclasses.dataclass(frozen=True)
class Plan:
    """How much to measure: seed counts, batchings, chunk length, how many timed steps and calls."""

    seeds: tuple[int, ...] = (1, 2, 5, 10, 20)
    batchings: tuple[str | None, ...] = (None,)  # None: the real loop's choice (run.batching or the default)
    chunk_epochs: int | None = None  # None: the config's run.log_every (the real loop's chunk)
    min_steps: int = 200
    min_calls: int = 5
    warmup_calls: int = 1
    real_epochs: int | None = None  # None: the config's training length
    memory_seeds: int = 20
    profile_epochs: int = 150  # epochs of the traced run (three chunks, a checkpoint written during the third)
    scale_samples: tuple[int, ...] = (10**4, 10**5, 10**6, 10**7)  # training samples of the scale table's rows
    scale_seeds: tuple[int, ...] = (1, 10)
    scale_steps: int = 256  # timed steps per resident row
    scale_budget_mb: float = 32.0  # train.data_budget_mb of the streamed rows (the two largest sizes)


QUICK = Plan(seeds=(1, 2, 10), chunk_epochs=10, min_steps=40, min_calls=3, real_epochs=100, profile_epochs=20,
             scale_samples=(10**4, 10**5), scale_seeds=(1, 2), scale_steps=32, scale_budget_mb=1.0)


@dataclasses.dataclass(frozen=True)
class Setting:
    """One composed configuration with its dataset and step config."""

    name: str
    cfg: config_lib.Config
    dataset: data_lib.Dataset
    step_cfg: train_lib.StepConfig


def compose(overrides, conf_dir: str = CONF_DIR) -> config_lib.Config:
    """A validated `Config` composed from `conf/` with Hydra overrides, as `experiments.run` sees it."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    config_lib.register()
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=conf_dir, version_base="1.3"):
            raw = hydra_compose(config_name="config", overrides=list(overrides))
    finally:
        GlobalHydra.instance().clear()
    return config_lib.validate(config_lib.to_config(raw))


def with_train(cfg: config_lib.Config, **changes) -> config_lib.Config:
    """`cfg` with the `train` fields of `changes` replaced."""
    return config_lib.validate(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **changes)))


def prepare(name: str, cfg: config_lib.Config) -> tuple[Setting, dict]:
    """The setting of `cfg`, and its dataset's build time on a cold (first) and a warm call."""
    jax.clear_caches()  # the first call pays the simulator's compile, as in a fresh process
    dataset, first = timed(run_lib.build_dataset, cfg)
    _, second = timed(run_lib.build_dataset, cfg)
    return Setting(name, cfg, dataset, run_lib.step_config(cfg, dataset)), {"first_s": first, "second_s": second}
