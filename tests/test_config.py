"""Config: every (system, noise, model) composes to its Table I column; bad configs fail early and clearly."""

from __future__ import annotations

import itertools

import pytest
from hydra.errors import HydraException
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from tcblran_jax import config as config_lib
from tcblran_jax.config import Config, ConfigError, to_config, validate

# Table I (docs/method.md §8), written out: (system, noise) -> tcBLRAN values, with BLRAN's where they differ.
TABLE_I = {
    ("pendulum", "clean"): dict(weight_decay=0.1, k_m=12, batch_size=32, gamma_fwd=1.0, gamma_tc=2.0, hidden=128),
    ("pendulum", "20db"): dict(weight_decay=1.0, k_m=12, batch_size=32, gamma_fwd=0.5, gamma_tc=0.5, hidden=128),
    ("vdp", "clean"): dict(weight_decay=1.0, k_m=32, batch_size=64, gamma_fwd=1.0, gamma_tc=0.01, hidden=192),
    ("vdp", "20db"): dict(weight_decay=1.0, k_m=32, batch_size=64, gamma_fwd=2.0, gamma_tc=2.0, hidden=192),
    ("duffing", "clean"): dict(weight_decay=0.01, k_m=12, batch_size=32, gamma_fwd=2.0, gamma_tc=0.5, hidden=128),
    ("duffing", "20db"): dict(weight_decay=1.0, k_m=12, batch_size=32, gamma_fwd=2.0, gamma_tc=0.5, hidden=128),
}
BLRAN_DIFFERS = {  # the values in parentheses; BLRAN always has gamma_tc = 0
    ("pendulum", "clean"): dict(weight_decay=0.01, gamma_fwd=2.0),
    ("vdp", "20db"): dict(gamma_fwd=1.0),
    ("duffing", "clean"): dict(weight_decay=0.1),
}
N_TRAIN = {"pendulum": 32, "vdp": 256, "duffing": 32}
COMMON = dict(lr=0.01, lr_decay=0.5, decay_epochs=[30, 100, 200, 400], epochs=600, grad_clip=0.05, k_tm=2,
              gamma_id=1.0, seeds=10, latent_dim=12)


def _expected(system, noise, model):
    row = dict(TABLE_I[(system, noise)])
    if model == "blran":
        row.update(BLRAN_DIFFERS.get((system, noise), {}))
        row["gamma_tc"] = 0.0
    return row | COMMON | {"n_train": N_TRAIN[system]}


@pytest.mark.parametrize("system,noise,model", list(itertools.product(["pendulum", "vdp", "duffing"],
                                                                      ["clean", "20db"], ["tcblran", "blran"])))
def test_composes_to_table_one(compose, system, noise, model):
    cfg = compose([f"system={system}", f"noise={noise}", f"model={model}"])
    assert isinstance(cfg, Config)
    want = _expected(system, noise, model)
    got = dict(
        weight_decay=cfg.train.weight_decay, k_m=cfg.model.k_m, batch_size=cfg.train.batch_size,
        gamma_fwd=cfg.model.gamma_fwd, gamma_tc=cfg.model.gamma_tc, hidden=cfg.model.hidden,
        n_train=cfg.system.n_train, lr=cfg.train.lr, lr_decay=cfg.train.lr_decay,
        decay_epochs=list(cfg.train.decay_epochs), epochs=cfg.train.epochs, grad_clip=cfg.train.grad_clip,
        k_tm=cfg.model.k_tm, gamma_id=cfg.model.gamma_id, seeds=cfg.train.seeds, latent_dim=cfg.model.latent_dim,
    )
    assert got == want
    assert cfg.system.name == system and cfg.model.name == model and cfg.noise.name == noise
    assert cfg.noise.snr_db == (None if noise == "clean" else 20.0)
    # the data settings (docs/method.md §3-5)
    assert cfg.system.dt == 0.1 and cfg.system.num_samples == 2200 and list(cfg.system.x0) == [0.8, 0.0]
    assert cfg.system.u_max == 0.15 and cfg.system.lift_dim == 64 and cfg.system.hold == 1
    assert cfg.data.num_eval == 30 and cfg.data.eval_steps == 250
    assert cfg.table.get("column") == f"{system}_{noise}_{model}"
    validate(cfg)  # every Table I column is a runnable config


def test_default_is_pendulum_clean_tcblran(compose):
    cfg = compose([])
    assert (cfg.system.name, cfg.noise.name, cfg.model.name) == ("pendulum", "clean", "tcblran")
    assert cfg.train.weight_decay == 0.1 and cfg.model.gamma_tc == 2.0


def test_any_snr_by_override_keeps_the_20db_column(compose):
    cfg = compose(["system=vdp", "noise=20db", "noise.snr_db=10"])
    assert cfg.noise.snr_db == 10.0
    assert cfg.model.gamma_fwd == 2.0 and cfg.model.gamma_tc == 2.0


def test_an_override_beats_the_table(compose):
    cfg = compose(["system=vdp", "model.hidden=16", "train.weight_decay=0.5"])
    assert cfg.model.hidden == 16 and cfg.train.weight_decay == 0.5


@pytest.mark.parametrize("override", ["train.epoch=5", "model.gama_tc=1.0", "sytem.dt=0.1"])
def test_misspelt_key_fails_at_composition(compose_raw, override):
    with pytest.raises((ConfigError, HydraException, OmegaConfBaseException)) as info:
        to_config(compose_raw([override]))
    assert override.split("=")[0].split(".")[-1] in str(info.value)


def test_misspelt_key_fails_in_to_config():
    with pytest.raises(ConfigError, match="epoch"):
        to_config(OmegaConf.create({"train": {"epoch": 5}}))
    with pytest.raises(ConfigError, match="gama_tc"):
        to_config({"model": {"gama_tc": 1.0}})


def test_to_config_types_values():
    cfg = to_config({"train": {"epochs": "7"}, "noise": {"snr_db": "12.5"}})
    assert cfg.train.epochs == 7 and cfg.noise.snr_db == 12.5
    assert to_config(cfg) is cfg


def test_non_numeric_snr_fails_in_to_config():
    with pytest.raises(ConfigError, match="snr_db"):
        to_config(OmegaConf.create({"noise": {"snr_db": "loud"}}))
    with pytest.raises(ConfigError, match="snr_db"):
        to_config({"noise": {"snr_db": "twenty"}})


def test_non_numeric_snr_fails_through_hydra(compose_raw):
    with pytest.raises((ConfigError, HydraException, OmegaConfBaseException)) as info:
        to_config(compose_raw(["noise=20db", "noise.snr_db=loud"]))
    assert "snr_db" in str(info.value)


BAD = [
    (["train.batch_size=64"], "train.batch_size"),  # pendulum: n_train = 32
    (["model.k_m=32"], "model.k_m"),  # k_m >= n_train
    (["model.k_m=40"], "model.k_m"),
    (["train.epochs=0"], "train.epochs"),
    (["train.epochs=-3"], "train.epochs"),
    (["train.lr=0"], "train.lr"),
    (["train.lr=-0.01"], "train.lr"),
    (["train.seeds=0"], "train.seeds"),
    (["system.dt=0"], "system.dt"),
    (["system.dt=-0.1"], "system.dt"),
    (["train.decay_epochs=[100,30]"], "train.decay_epochs"),
    (["train.decay_epochs=[30,30]"], "train.decay_epochs"),
    (["system=from_file"], "data.path"),
    (["system.name=nosuchsystem"], "system.name"),
    (["system=vdp", "train.batch_size=300"], "train.batch_size"),
    (["system.n_train=1"], "system.n_train"),
    (["train.grad_clip=0"], "train.grad_clip"),
]


@pytest.mark.parametrize("overrides,field", BAD, ids=[" ".join(o) for o, _ in BAD])
def test_validate_rejects(compose, overrides, field):
    cfg = compose(overrides)
    with pytest.raises(ConfigError) as info:
        validate(cfg)
    assert field in str(info.value), f"{overrides}: {info.value}"


CHOICES = [
    ("model.discretization=rk4", "[euler, expm]"),
    ("data.split=train", "[test, validation]"),
    ("data.eval_ics=middle", "[dataset_tail, window_tail]"),
    ("model.ensemble=mode", "[none, mean, median]"),
    ("run.batching=pmap", "[vmap, map]"),
]


@pytest.mark.parametrize("override,allowed", CHOICES)
def test_unknown_choices_fail_at_composition_naming_the_allowed_ones(compose, override, allowed):
    with pytest.raises((ConfigError, HydraException, OmegaConfBaseException)) as info:
        compose([override])
    message = f"{info.value} {info.value.__cause__}"  # Hydra prints both
    assert allowed in message and override.split("=")[1] in message


def test_choices_compare_as_strings_and_record_as_strings(compose):
    cfg = validate(compose(["model.discretization=expm", "model.ensemble=median"]))
    assert cfg.model.discretization == "expm" and cfg.model.ensemble == "median"
    recorded = config_lib.recorded(cfg)
    assert recorded["model"]["discretization"] == "expm" and type(recorded["model"]["ensemble"]) is str
    assert "run" not in recorded


def test_validate_accepts_from_file_with_a_path(compose):
    cfg = validate(compose(["system=from_file", "data.path=/some/file.npz", "train.batch_size=8"]))
    assert cfg.system.n_train is None and cfg.data.path == "/some/file.npz"


def test_validate_returns_the_config(compose):
    cfg = compose(["system=duffing", "noise=20db"])
    assert validate(cfg) is cfg


def test_registered_schema_is_the_config_dataclass():
    from hydra.core.config_store import ConfigStore

    config_lib.register()
    node = ConfigStore.instance().load("schema.yaml").node
    assert OmegaConf.get_type(node) is Config
