"""Every config composes and validates: the grid, the named variants and the debug config."""

import os

import pytest

from tcblran_jax import config as config_lib
from tcblran_studies.grid import MODELS, NOISES, SYSTEMS


from tests.conftest import CONF_DIR

CELLS = [(s, n, m) for s in SYSTEMS for n in NOISES for m in MODELS]
EXPERIMENTS = {  # conf/experiment/NAME.yaml -> (field, value) it sets
    "stab": ("model.gamma_stab", 1.0),
    "ed": ("model.gamma_ed", 1.0),
    "ema": ("train.ema_decay", 0.99),
    "steps2400": ("train.steps", 2400),
    "steps9600": ("train.steps", 9600),
    "tc50": ("model.tc_start_epoch", 50),
    "traj2": ("data.train_trajectories", 2),
    "traj4": ("data.train_trajectories", 4),
    "control_data": ("system.u_max", 1.0),  # and system.n_train=256
    "classical_ft": ("model.operator", {"_target_": "tcblran_jax.pieces.FreeOperator", "start": "classical"}),
    "classical_b": ("model.operator", {"_target_": "tcblran_jax.pieces.FreeOperator", "start": "classical",
                                        "learn": "input"}),
    "classical_xcorr": ("model.terms", {"input_correlation": {"_target_": "tcblran_jax.pieces.InputCorrelation",
                                                              "weight": 1.0}}),
    "classical_lstsq": ("model.operator", {"_target_": "tcblran_jax.pieces.LeastSquaresOperator", "ridge": 1e-4,
                                           "form": "bilinear", "refit": True}),
    "tcblran_h20": ("model.k_m", 20),
}
PLUS_OPTIONS = ("name", "gamma_stab", "stab_radius", "ensemble")  # what tcblran_plus adds to tcblran


def _field(cfg, dotted: str):
    for name in dotted.split("."):
        cfg = getattr(cfg, name)
    return cfg


def _group(name: str) -> set[str]:
    return {f[: -len(".yaml")] for f in os.listdir(os.path.join(CONF_DIR, name)) if f.endswith(".yaml")}


@pytest.mark.parametrize("system,noise,model", CELLS)
def test_every_grid_cell_composes_with_its_table_column(compose, system, noise, model):
    cfg = config_lib.validate(compose([f"system={system}", f"noise={noise}", f"model={model}"]))
    assert (cfg.system.name, cfg.noise.name, cfg.model.name) == (system, noise, model)
    assert cfg.table == {"column": f"{system}_{noise}_{model}"} and cfg.experiment is None


@pytest.mark.parametrize("system,noise", [(s, n) for s in SYSTEMS for n in NOISES])
def test_tcblran_plus_is_the_tcblran_column_plus_its_options(compose, system, noise):
    plus, tc = (config_lib.recorded(compose([f"system={system}", f"noise={noise}", f"model={m}"]))
                for m in ("tcblran_plus", "tcblran"))
    assert plus.pop("table") == {"column": f"{system}_{noise}_tcblran_plus"}
    assert tc.pop("table") == {"column": f"{system}_{noise}_tcblran"}
    for options in (plus["model"], tc["model"]):
        for name in PLUS_OPTIONS:
            options.pop(name)
    assert plus == tc


def test_every_experiment_file_is_checked():
    assert _group("experiment") == set(EXPERIMENTS)


def test_the_top_level_conf_is_the_one_tree_and_the_wheel_lists_every_folder_of_it():
    import tomllib

    from tests.helpers import REPO

    assert CONF_DIR == os.path.join(REPO, "conf") and not os.path.exists(os.path.join(REPO, "experiments", "conf"))
    with open(os.path.join(REPO, "pyproject.toml"), "rb") as f:
        setuptools = tomllib.load(f)["tool"]["setuptools"]
    assert setuptools["package-dir"] == {"experiments.conf": "conf"}
    folders = {"experiments." + os.path.relpath(root, REPO).replace(os.sep, ".") for root, _, _ in os.walk(CONF_DIR)
               if "__pycache__" not in root}
    assert folders == {p for p in setuptools["packages"] if p.startswith("experiments.conf")}
    code = {os.path.relpath(root, REPO).replace(os.sep, ".") for top in ("tcblran_jax", "tcblran_studies", "tcblran_bench",
                                                                          "experiments")
            for root, _, names in os.walk(os.path.join(REPO, top)) if "__init__.py" in names}
    assert code == {p for p in setuptools["packages"] if not p.startswith("experiments.conf")}


@pytest.mark.parametrize("name", sorted(EXPERIMENTS))
def test_an_experiment_sets_its_option_and_records_its_name(compose, name):
    field, value = EXPERIMENTS[name]
    default = _field(config_lib.validate(compose([])), field)
    cfg = config_lib.validate(compose([f"+experiment={name}"]))
    assert cfg.experiment == name and _field(cfg, field) == value != default
    assert config_lib.recorded(cfg)["experiment"] == name  # in results.json and the fingerprint
    over_table = config_lib.validate(compose(["system=vdp", "noise=20db", "model=tcblran_plus", f"+experiment={name}"]))
    assert _field(over_table, field) == value and over_table.table["column"] == "vdp_20db_tcblran_plus"


def test_the_debug_config_is_small_and_takes_further_overrides(compose):
    cfg = config_lib.validate(compose(["+debug=small"]))
    assert (cfg.train.seeds, cfg.model.hidden, cfg.run.log_every, cfg.run.checkpoint_every) == (2, 16, 5, 5)
    assert cfg.peers == ["dmdc"] and cfg.experiment is None
    more = config_lib.validate(compose(["+debug=small", "+experiment=tc50", "system=vdp", "train.epochs=10",
                                        "model.hidden=8"]))
    assert (more.train.epochs, more.model.hidden, more.model.tc_start_epoch, more.train.seeds) == (10, 8, 50, 2)
    assert more.train.batch_size == 64  # the vdp table column still applies


def test_the_beyond_steps_name_existing_experiments():
    from experiments import beyond

    from tcblran_studies import control_selection
    from tcblran_studies.control_grid import REGIMES
    from tcblran_studies.protocol import CANDIDATES

    named = {a.split("=", 1)[1] for step in beyond.commands() for a in step if a.startswith("+experiment=")}
    protocol = {a.split("=", 1)[1] for c in CANDIDATES.values() for a in c if a.startswith("+experiment=")}
    studied = named | (set(REGIMES) - {"paper"}) | protocol | set(control_selection.CANDIDATES)
    assert studied == _group("experiment")  # the control grid's, the protocol's, the control selection's


def _launcher(overrides):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        launcher = compose(config_name="config", overrides=overrides, return_hydra_config=True).hydra.launcher
    GlobalHydra.instance().clear()
    return launcher


@pytest.mark.parametrize("overrides,jobs", [
    ([], None),
    (["hydra/launcher=parallel"], 2),
    (["hydra/launcher=parallel", "hydra.launcher.n_jobs=-1"], 4),
    (["hydra/launcher=ray_local"], 4),
    (["hydra/launcher=ray_local", "hydra.launcher.ray.remote.num_cpus=2"], 2),
])
def test_a_launcher_config_says_how_many_jobs_share_the_cores(monkeypatch, overrides, jobs):
    import experiments
    from experiments.run import concurrent_jobs

    if "ray" in " ".join(overrides):
        pytest.importorskip("hydra_plugins.hydra_ray_launcher", reason="the [ray] extra is not installed")
    monkeypatch.setattr(experiments, "usable_cores", lambda: 4)
    assert concurrent_jobs(_launcher(overrides)) == jobs
