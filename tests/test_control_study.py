"""The control study and its command on a tiny trained run: every controller scored, the files
written, the bound kept; bad arguments refused in one line."""

from __future__ import annotations

import json
import os
import pathlib
import shutil

import jax
import numpy as np
import pytest
from omegaconf import OmegaConf

from experiments import control as command
from experiments import control_grid as grid_command
from experiments import control_iterations as iterations_command
from tcblran_jax import config as config_lib
from tcblran_jax import model as model_lib
from tcblran_jax import run as run_lib
from tcblran_jax import train as train_lib
from tcblran_jax.config import ConfigError
from tcblran_jax.choices import Split
from tcblran_jax.control import MPC, Task
from tcblran_jax.loading import read_results
from tcblran_studies import control as study_lib
from tcblran_studies import control_grid, control_iterations, control_report
from tcblran_studies.control_choice import Choice, initial_params

from helpers import cli

TINY = {"train": {"seeds": 2, "epochs": 10}, "model": {"hidden": 16, "ensemble": "median"}, "peers": ["dmdc"],
        "run": {"log_every": 5, "checkpoint_every": 5, "checkpoint_min_s": 0}}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("grid") / "paper" / "runs" / "tiny")
    run_lib.train_and_evaluate(config_lib.to_config(TINY), out)
    return out


def _command(run_dir, out, **control):
    base = OmegaConf.structured(command.ControlCommand)
    return OmegaConf.merge(base, {"run_dir": run_dir, "out": out,
                                  "control": {"num_ics": 2, "steps": 4, "seeds": 1, "horizon": 3, **control}})


@pytest.mark.slow  # trains a run and compiles six closed loops (about a minute on 2 cores)
def test_the_study_scores_every_controller_and_writes_its_files(run_dir, tmp_path):
    paths, text = command.run(_command(run_dir, str(tmp_path / "track")))
    assert all(os.path.isfile(p) for p in paths) and text == pathlib.Path(paths[1]).read_text()
    with open(tmp_path / "track" / control_report.RESULTS) as f:
        results = json.load(f)
    methods = results["methods"]
    assert list(methods) == ["none", "oracle", "edmdc", "bilinear_edmd", "tcblran", "tcblran_median"]
    assert results["num_ics"] == 2 and results["steps"] == 4 and results["mpc"]["u_max"] == 0.15
    assert all(m["bound_violations"] == 0 and m["max_abs_u"] <= 0.15 for m in methods.values())
    assert methods["none"]["relative_to_none"]["median"] == 1.0
    assert methods["oracle"]["relative_to_none"]["max"] < 0.5  # the true model tracks
    assert np.shape(methods["tcblran"]["per_ic"]) == (1, 2) and np.shape(methods["oracle"]["per_ic"]) == (1, 2)
    assert methods["tcblran"]["solve_ms"]["median"] > 0


@pytest.mark.slow
def test_the_grid_summary_reads_the_studies(run_dir, tmp_path):
    out = os.path.dirname(os.path.dirname(os.path.dirname(run_dir)))
    make = grid_command.settings_maker(command.ControlSettings(num_ics=2, steps=3, seeds=1, horizon=2))
    shutil.copytree(run_dir, run_dir + "_copy")  # a second run trained on the same data
    alone = tmp_path / "alone"
    shutil.copytree(os.path.join(out, "paper", "runs"), alone / "paper" / "runs")
    runs = control_grid.run_dirs(out, "paper", ["pendulum"], ["clean"])
    control_grid.run_studies(out, "paper", ["regulate"], runs, make, log=lambda _: None, jobs=2)
    control_grid.run_studies(str(alone), "paper", ["regulate"], control_grid.run_dirs(str(alone), "paper", ["pendulum"],
                             ["clean"]), make, log=lambda _: None, jobs=1)
    for r in runs:  # two worker processes make what this process makes, to the last digit
        parallel, serial = (json.loads(pathlib.Path(control_grid.study_dir(o, "paper", r, "regulate"),
                                                    control_report.RESULTS).read_text())["methods"] for o in (out, str(alone)))
        assert {k: m["per_ic"] for k, m in parallel.items()} == {k: m["per_ic"] for k, m in serial.items()}
    methods = [set(json.loads(pathlib.Path(control_grid.study_dir(out, "paper", r, "regulate"), control_report.RESULTS)
                              .read_text())["methods"]) for r in runs]
    assert {"oracle", "edmdc", "bilinear_edmd"} <= methods[0] and not methods[1] & {"oracle", "edmdc", "bilinear_edmd"}
    assert "the first run trained on the same data" in pathlib.Path(
        control_grid.study_dir(out, "paper", runs[1], "regulate"), control_report.TABLE).read_text()
    doc, text = control_grid.write_summary(out, "test", 1.0)
    assert list(doc["settings"]) == ["paper/pendulum/clean/regulate"]
    assert set(doc["settings"]["paper/pendulum/clean/regulate"]["methods"]) == methods[0]  # the anchors, once
    assert text == pathlib.Path(out, "control_summary.md").read_text()
    assert "| paper | regulate | pendulum | clean |" in text


def test_the_grid_command_passes_its_control_section_to_every_study():
    make = grid_command.settings_maker(command.ControlSettings(horizon=7, seeds=2, disturbance_gain=1.0))
    s = make("regulate", 0.5)
    assert (s.task, s.mpc.horizon, s.mpc.u_max, s.mpc.disturbance_gain, s.seeds) == (Task.regulate, 7, 0.5, 1.0, 2)


def test_the_grid_command_without_training_summarises_what_it_finds(tmp_path):
    cfg = OmegaConf.merge(OmegaConf.structured(grid_command.ControlGridConfig),
                          {"out": str(tmp_path), "train": False, "systems": ["pendulum"]})
    text = grid_command.run(cfg)
    assert "| regime | task |" in text and json.loads((tmp_path / "control_summary.json").read_text())["settings"] == {}


@pytest.mark.parametrize("field, value, message", [("systems", ["pendulm"], "systems="), ("tasks", ["steer"], "tasks="),
                                               ("regimes", [], "regimes="), ("control", {"horizon": 0}, "control.horizon=0"),
                                               ("pick", ["classical_fx"], "pick="), ("jobs", 0, "jobs=0")])
def test_the_grid_command_refuses_bad_arguments_before_training(field, value, message, monkeypatch):
    monkeypatch.setattr(grid_command, "train", lambda *a: pytest.fail("trained before refusing"))
    cfg = OmegaConf.merge(OmegaConf.structured(grid_command.ControlGridConfig), {field: value})
    with pytest.raises(ConfigError, match=message):
        grid_command.run(cfg)


@pytest.mark.parametrize("field, value, message", [("num_ics", 0, "control.num_ics=0"), ("steps", -1, "control.steps=-1")])
def test_bad_study_sizes_are_refused(field, value, message):
    with pytest.raises(ConfigError, match=message):
        command.setting(command.ControlSettings(**{field: value}), 0.15)


def test_the_command_refuses_a_folder_that_is_not_a_run(tmp_path):
    proc = cli("experiments.control", f"run_dir={tmp_path}")
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "holds no results.json" in proc.stderr


@pytest.mark.slow  # the module's run fixture trains a run (18 s); the other fast tests here need none
def test_a_study_on_the_validation_split_starts_from_its_own_trajectories(run_dir):
    test, validation = (study_lib.problem(run_dir, study_lib.Setting(Task.track, MPC(), num_ics=3, steps=4, split=s))
                        for s in (Split.test, Split.validation))
    assert test.reference.shape == validation.reference.shape == (3, 5, 2)
    assert np.all(np.abs(test.x0 - validation.x0) > 1e-6)  # other initial states, other references
    np.testing.assert_array_equal(test.reference[:, 0], test.x0)
    np.testing.assert_array_equal(validation.reference[:, 0], validation.x0)


def test_the_iterations_table_compares_each_count_with_the_most():
    rows = [{"run": "paper/r", "task": "track", "controller": "oracle", "iterations": c, "relative_to_none": v}
            for c, v in ((1, 0.3), (2, 0.22), (5, 0.2))]
    line = control_iterations.table(rows).splitlines()[2]
    assert line == "| paper/r | track | oracle | 0.3 | 0.22 | 0.2 | 1.5 |"


@pytest.mark.slow  # compiles two tasks x two counts x five controllers
def test_the_iterations_study_runs_every_controller_at_every_count(run_dir, tmp_path):
    rows = control_iterations.measure([run_dir], [1, 2], num_ics=2, seeds=1, steps=3, log=lambda _: None)
    assert {(r["task"], r["iterations"]) for r in rows} == {(t, c) for t in ("track", "regulate") for c in (1, 2)}
    assert {r["controller"] for r in rows} == {"oracle", "edmdc", "bilinear_edmd", "tcblran", "tcblran_median"}
    text = control_iterations.write(str(tmp_path / "it"), rows, "test")
    assert "| paper/tiny | track | oracle |" in text and (tmp_path / "it.json").is_file()


@pytest.mark.parametrize("overrides, needle", [({"iterations": [3]}, "two or more counts"),
                                               ({"iterations": [0, 2]}, "two or more counts >= 1"),
                                               ({"runs": []}, "missing argument runs"),
                                               ({"num_ics": 0}, "num_ics=0 must be >= 1")])
def test_bad_iteration_study_arguments_are_refused(overrides, needle):
    cfg = OmegaConf.merge(OmegaConf.structured(iterations_command.ControlIterationsConfig), {"runs": ["r"]}, overrides)
    with pytest.raises(ConfigError, match=needle):
        iterations_command.run(cfg)


@pytest.mark.slow  # the module's run fixture, and closed loops of three controllers
def test_the_chosen_controller_is_its_seeds_best_candidate_on_the_validation_states(run_dir):
    base = dict(num_ics=2, steps=4, seeds=2, anchors=False)
    plain = study_lib.study(run_dir, study_lib.Setting(Task.track, MPC(horizon=3), **base))[0]
    trained = study_lib.study(run_dir, study_lib.Setting(Task.track, MPC(horizon=3), **base,
                                                         choice=Choice(blend=(1.0,), ics=3)))[0]
    assert list(trained["methods"]) == ["none", "tcblran_median", "tcblran_chosen"]  # in place of the seeds' own
    assert trained["methods"]["tcblran_chosen"]["per_ic"] == plain["methods"]["tcblran"]["per_ic"]  # weight 1: trained
    prob = study_lib.problem(run_dir, study_lib.Setting(Task.track, MPC(horizon=3), **base, choice=Choice((0.0, 1.0), 3)))
    errors = np.asarray(prob.choice["validation_relative_to_none"])
    assert errors.shape == (2, 2) and prob.choice["ics"] == 3 and prob.choice["members"] == [0, 1]
    assert prob.choice["chosen_blend"] == [[0.0, 1.0][k] for k in np.argmin(errors, axis=1)]
    # the initial parameters derived again are what the seeds' keys draw (eager: its random draws round apart)
    results = read_results(run_dir)
    cfg = run_lib.recorded_config(results)
    dataset = run_lib.build_dataset(cfg)
    spec, start = run_lib.fitted_model(cfg, dataset)
    initial = initial_params(results, dataset, prob.model)
    init_keys, _ = train_lib.seed_keys(cfg.train.seed, cfg.train.seeds)
    for s in range(cfg.train.seeds):
        with jax.disable_jit():
            reference = model_lib.init_params(spec, init_keys[s], start.data, start.fitted)
        for got, want in zip(jax.tree.leaves(initial), jax.tree.leaves(reference)):
            np.testing.assert_allclose(np.asarray(got[s]), np.asarray(want), rtol=1e-5, atol=1e-6)


def test_the_grid_runs_the_anchors_once_per_training_data_across_its_commands(tmp_path):
    config = {"system": {"name": "pendulum", "u_max": 0.5}, "noise": {"name": "clean"}, "data": {"seed": 0}}
    runs = []
    for name, data in (("a", config["data"]), ("b", config["data"]), ("c", {"seed": 1})):
        run = tmp_path / "paper" / "runs" / name
        run.mkdir(parents=True)
        (run / "results.json").write_text(json.dumps({"config": config | {"data": data}, "data": {}}))
        runs.append(str(run))
    plain = grid_command.settings_maker(command.ControlSettings(horizon=7))
    chosen = grid_command.settings_maker(command.ControlSettings(horizon=7, choose=True))

    def anchors(make):
        return {os.path.basename(run): s.anchors for _, run, s, _ in
                control_grid.pending_studies(str(tmp_path), "paper", ["track"], runs, make)}

    assert anchors(chosen) == {"a": True, "b": False, "c": True}  # once per training data (a and b share theirs)
    study = pathlib.Path(control_grid.study_dir(str(tmp_path), "paper", runs[1], "track"))  # b's plain study ran them
    study.mkdir(parents=True)
    record = control_grid.setting_record(plain("track", 0.5)) | {"anchors": True}
    (study / control_report.RESULTS).write_text(json.dumps(record))
    assert anchors(chosen) == {"a": False, "b": False, "c": True}  # the chosen studies of a and b need not
    for other in ({"asked": record["asked"] | {"num_ics": 10}}, {"anchors": False}, {"asked": None}):
        (study / control_report.RESULTS).write_text(json.dumps({k: v for k, v in (record | other).items() if v is not None}))
        assert anchors(chosen) == {"a": True, "b": False, "c": True}, other  # other states, none run, sizes unknown
    (study / control_report.RESULTS).write_text(json.dumps(record))
    assert {os.path.basename(run): s.anchors for _, run, s, _ in  # b's study serves a command that studies only a
            control_grid.pending_studies(str(tmp_path), "paper", ["track"], runs[:1], chosen)} == {"a": False}


def test_the_grid_studies_only_the_runs_it_is_told_to(tmp_path, monkeypatch):
    base = {"system": {"name": "pendulum", "u_max": 0.5}, "noise": {"name": "clean"}}
    for name, model, experiment in (("p", "blran", None), ("q", "tcblran", "ema"), ("r", "classical_ft", "classical_ft")):
        run = tmp_path / "paper" / "runs" / name
        run.mkdir(parents=True)
        config = base | {"model": {"name": model}, "experiment": experiment}
        (run / "results.json").write_text(json.dumps({"config": config, "data": {}}))
    (tmp_path / "paper" / "runs" / "s").mkdir()  # a run whose recorded config names no model: no name to answer to
    (tmp_path / "paper" / "runs" / "s" / "results.json").write_text(json.dumps({"config": base | {"model": [1]}, "data": {}}))

    def studied(*names):
        return [os.path.basename(r) for r in control_grid.run_dirs(str(tmp_path), "paper", ["pendulum"], ["clean"], names)]

    assert studied() == ["p", "q", "r", "s"]  # every run, a user's own models' too
    assert studied("classical_ft") == ["r"] and studied("ema") == ["q"] and studied("tcblran", "blran") == ["p", "q"]
    monkeypatch.setattr(grid_command, "train", lambda *a: pytest.fail("trained before refusing"))
    cfg = OmegaConf.merge(OmegaConf.structured(grid_command.ControlGridConfig),
                          {"out": str(tmp_path), "regimes": ["paper"], "study": ["classical_fd"]})
    with pytest.raises(ConfigError, match=r"study=\['classical_fd'\]: no model, variant or run in"):
        grid_command.run(cfg)


def test_the_grid_refuses_to_reuse_a_study_made_with_other_settings_before_training(tmp_path, monkeypatch):
    run = tmp_path / "paper" / "runs" / "r"
    run.mkdir(parents=True)
    (run / "results.json").write_text(json.dumps({"config": {"system": {"name": "pendulum", "u_max": 0.5},
                                                             "noise": {"name": "clean"}}, "data": {}}))
    made = grid_command.settings_maker(command.ControlSettings(horizon=7))("track", 0.5)
    study = pathlib.Path(control_grid.study_dir(str(tmp_path), "paper", str(run), "track"))
    study.mkdir(parents=True)
    (study / control_report.RESULTS).write_text(json.dumps(control_grid.setting_record(made)))
    control_grid.check_existing(str(tmp_path), "paper", "track", [str(run)],
                                grid_command.settings_maker(command.ControlSettings(horizon=7)))  # the same: reused
    monkeypatch.setattr(grid_command, "train", lambda *a: pytest.fail("trained before refusing"))
    for control, needle in [({"horizon": 5}, "mpc.horizon=7, this command asks 5"), ({"horizon": 7, "split": "validation"}, "split=test"),
                            ({"horizon": 7, "num_ics": 10}, "asked.num_ics=None, this command asks 10"),
                            ({"horizon": 7, "seeds": 3}, "asked.seeds=None, this command asks 3")]:
        cfg = OmegaConf.merge(OmegaConf.structured(grid_command.ControlGridConfig),
                              {"out": str(tmp_path), "systems": ["pendulum"], "noises": ["clean"], "regimes": ["paper"],
                               "tasks": ["track"], "control": control})
        with pytest.raises(ConfigError, match=needle):
            grid_command.run(cfg)
    assert sorted(p.name for p in study.iterdir()) == [control_report.RESULTS]  # nothing written or removed
    # a study made before the sizes were recorded: they cannot be compared, the rest still is
    (study / control_report.RESULTS).write_text(json.dumps({k: v for k, v in control_grid.setting_record(made).items()
                                                            if k != "asked"}))
    control_grid.check_existing(str(tmp_path), "paper", "track", [str(run)],
                                grid_command.settings_maker(command.ControlSettings(horizon=7, num_ics=10)))
    with pytest.raises(ConfigError, match="mpc.horizon=7, this command asks 5"):
        control_grid.check_existing(str(tmp_path), "paper", "track", [str(run)],
                                    grid_command.settings_maker(command.ControlSettings(horizon=5)))
