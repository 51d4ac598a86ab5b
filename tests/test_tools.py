"""The tool entry points are Hydra apps: help works, arguments are typed, bad input is one line."""

import sys

import numpy as np
import pytest

from tcblran_jax import config as config_lib
from tcblran_jax import export, loading
from tcblran_jax import run as run_lib

from tests.helpers import REPO, cli


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("tool_run")
    cfg = config_lib.to_config({"train": {"seeds": 2, "epochs": 5}, "model": {"hidden": 16}, "peers": ["dmdc"],
                                "run": {"log_every": 5}})
    run_lib.train_and_evaluate(cfg, str(out))
    return out


def _slow(*values):
    return pytest.param(*values, marks=pytest.mark.slow)  # CI's budget: two commands by default, all with -m slow


@pytest.mark.parametrize("module, key", [("experiments.predict", "run_dir"), _slow("experiments.export", "run_dir"),
                                         _slow("experiments.protocol", "select_seeds"),
                                         _slow("experiments.ablate", "compare"), _slow("experiments.data_seeds", "grids"),
                                         _slow("experiments.beyond", "dry_run"),
                                         _slow("experiments.benchmark", "torch_python"),
                                         ("experiments.control", "allow_target")])
def test_help_names_the_command_and_its_keys(module, key):
    import ast
    import importlib.util

    proc = cli(module, "--help", timeout=120)
    script = {"experiments.beyond": None, "experiments.benchmark": None}.get(module, "tcblran-" + module.split(".")[1]
                                                                         .replace("_", "-"))
    names = f"{script} (python -m {module})" if script else f"python -m {module}"
    assert proc.returncode == 0 and proc.stdout.startswith(f"{names} [key=value ...]"), proc.stdout[:200]
    with open(importlib.util.find_spec(module).origin) as f:  # its docstring, without importing it
        usage = ast.get_docstring(ast.parse(f.read())).splitlines()[0]
    assert f"\n{key}:" in proc.stdout and usage in proc.stdout  # the command's own usage text
    assert "== Configuration groups ==" not in proc.stdout  # no group but their own (control names its in its text)


def test_export_npz_from_the_command_line_is_the_loaded_model(run_dir, tmp_path):
    proc = cli("experiments.export", f"run_dir={run_dir}", "format=npz", f"output={tmp_path / 'm.npz'}", timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    exported, loaded = export.load_model(str(tmp_path / "m.npz")), loading.load_run(str(run_dir))
    y0, u = np.random.default_rng(0).normal(size=(3, 64)), np.random.default_rng(1).uniform(-0.1, 0.1, (3, 4, 1))
    np.testing.assert_array_equal(np.asarray(exported.predict(y0, u)), np.asarray(loaded.predict(y0, u)))


@pytest.mark.parametrize("args, needle", [(["format=npz"], "missing argument run_dir"),
                                          _slow(["run_dir=/no/such/run"], "holds no results.json"),
                                          _slow(["num_steps=0", "run_dir=x"], "num_steps=0 must be >= 1")])
def test_bad_export_arguments_are_one_line(args, needle):
    proc = cli("experiments.export", *args, timeout=120)
    assert proc.returncode == 2 and needle in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_predict_names_missing_arguments():
    proc = cli("experiments.predict", "run_dir=x", timeout=120)
    assert proc.returncode == 2 and "missing argument(s) ['input=...', 'output=...']" in proc.stderr


def test_a_launcher_without_its_plugin_names_the_extra_to_install():
    from hydra.errors import MissingConfigException

    from tcblran_jax.cli import hydra_error_line

    err = MissingConfigException("In 'hydra/launcher/local': Could not find 'hydra/launcher/submitit_local'\n\n"
                                 "Config search path:\n\tprovider=hydra, path=pkg://hydra.conf")
    assert hydra_error_line(err).endswith("pip install 'tcblran-jax[slurm]')")
    assert "\n" not in hydra_error_line(err) and "search path" not in hydra_error_line(err)


def test_a_sweep_ends_with_the_table_of_its_jobs(run_dir, tmp_path, capsys):
    import shutil
    import types

    from tcblran_studies.jobs import JobTable

    shutil.copytree(run_dir, tmp_path / "0_pendulum_clean_tcblran")
    (tmp_path / "1_pendulum_clean_blran").mkdir()  # a job that did not finish
    JobTable().on_multirun_end(types.SimpleNamespace(hydra=types.SimpleNamespace(sweep=types.SimpleNamespace(
        dir=str(tmp_path)))))
    out = capsys.readouterr().out
    assert "2 jobs in" in out and "| 1_pendulum_clean_blran | - | not finished (no results.json) |" in out
    assert "| 0_pendulum_clean_tcblran | pendulum/clean/tcblran | finished |" in out


def _commands():
    """(module, its config folder, its config name) of every command, read from its `hydra.main`."""
    import pathlib
    import re

    for path in sorted((pathlib.Path(REPO) / "experiments").glob("*.py")):
        found = re.search(r'config_path=experiments\.(\w+), config_name="(\w+)"', path.read_text())
        if found:
            yield f"experiments.{path.stem}", found.group(1), found.group(2)


def test_every_command_spells_debugging_run_debug(monkeypatch):
    import importlib

    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    import experiments
    from tcblran_jax import cli as cli_lib

    commands = list(_commands())
    assert len(commands) >= 14
    for module, folder, name in commands:
        importlib.import_module(module)  # registers its schema
        GlobalHydra.instance().clear()
        with initialize_config_dir(config_dir=getattr(experiments, folder), version_base="1.3"):
            assert compose(config_name=name, overrides=["run.debug=true"]).run.debug is True, module
            with pytest.raises((HydraException, OmegaConfBaseException, ValueError)) as err:
                compose(config_name=name, overrides=["debug=true"])
            if not isinstance(err.value, (HydraException, OmegaConfBaseException)):  # the commands with a debug group
                assert cli_lib._from_hydra(err.value) and cli_lib.hydra_error_line(err.value).endswith(
                    "tracebacks: run.debug=true)"), module
    GlobalHydra.instance().clear()
    monkeypatch.setenv("TCBLRAN_DEBUG", "")
    for argv, debugging in ((["x", "run.debug=true"], True), (["x", "debug=true"], False), (["x"], False)):
        monkeypatch.setattr(sys, "argv", argv)
        assert cli_lib._debugging() is debugging


def test_the_commands_start_without_the_libraries_only_their_work_needs():
    """A refused run or study, or a `--help`, answers without importing what only the work needs
    (about 3 s of a 2-core machine's start): the run neither the plotting, the simulator, the
    checkpoints nor the MPC's solvers; the control study not the plotting. Each is imported on use."""
    import subprocess

    code = ("import sys; import experiments.run, tcblran_jax; "
            "run = [m for m in ('matplotlib', 'diffrax', 'orbax.checkpoint', 'qpax', 'optimistix') if m in sys.modules]; "
            "import experiments.control; print(run, [m for m in ('matplotlib', 'diffrax') if m in sys.modules])")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[] []"


def test_the_commands_collect_garbage_rarely_and_skip_the_last_full_pass_at_exit():
    """`import experiments` makes full collections rarer (gen-2 threshold 100) and freezes the heap
    as the last exit handler: a handler registered after the import still runs before the freeze
    (sees nothing frozen), one registered before it runs after (sees the frozen heap)."""
    import subprocess

    code = ("import atexit, gc; atexit.register(lambda: print('after', gc.get_freeze_count() > 0)); "
            "import experiments; atexit.register(lambda: print('before', gc.get_freeze_count() == 0)); "
            "print(gc.get_threshold()[2])")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["100", "before", "True", "after", "True"]
