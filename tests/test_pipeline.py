"""End to end: the reproduce pipeline on a shrunk grid, predict round trip, a user's own file."""

import json
import os

import numpy as np
import pytest
from omegaconf import OmegaConf

from experiments import CONF_DIR

from tcblran_jax import config as config_lib
from tcblran_jax import evaluate as eval_lib
from tcblran_jax import loading
from tcblran_jax import run as run_lib
from tcblran_jax.systems import random_control, simulate, vdp
from tcblran_studies.grid import NOISES, PAPER_MODELS, SYSTEMS

from tests.helpers import SMALL, cli


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    out = tmp_path_factory.mktemp("repro")
    proc = cli("experiments.reproduce", f"hydra.sweep.dir={out}/runs", "system=pendulum", *SMALL, "train.epochs=10",
               timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def test_reproduce_writes_every_output(grid):
    for name in ("summary.json", "summary.md"):
        assert (grid / name).stat().st_size > 0
    for stem in ("error_boxplots", "error_vs_time_pendulum", "trajectory_pendulum"):
        for ext in ("png", "pdf"):
            assert (grid / "figures" / f"{stem}.{ext}").stat().st_size > 1000
    summary = json.loads((grid / "summary.json").read_text())
    assert set(summary["table"]) == {"pendulum/clean", "pendulum/20db"}
    for entry in summary["table"].values():
        assert set(entry["models"]) == {"blran", "tcblran"}
        assert "dmdc" in entry["peers"]
    for run in ("pendulum_clean_blran", "pendulum_clean_tcblran", "pendulum_20db_blran", "pendulum_20db_tcblran"):
        for name in ("results.json", "metrics.jsonl", "timing.json", "error_vs_time.png"):
            assert (grid / "runs" / run / name).exists(), (run, name)
    md = (grid / "summary.md").read_text()
    assert "| pendulum/clean |" in md and "| pendulum/20db |" in md


@pytest.mark.slow  # CI's budget: run before resolving (pytest -m slow)
def test_reproduce_reuses_finished_runs(grid):
    before = {p: os.path.getmtime(grid / "runs" / p / "metrics.jsonl") for p in os.listdir(grid / "runs")
              if (grid / "runs" / p).is_dir()}
    proc = cli("experiments.reproduce", f"hydra.sweep.dir={grid}/runs", "system=pendulum", "noise=clean",
               "model=tcblran", *SMALL, "train.epochs=10", timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert os.path.getmtime(grid / "runs" / "pendulum_clean_tcblran" / "metrics.jsonl") == before["pendulum_clean_tcblran"]


def test_reproduce_sweeps_the_papers_grid_and_refuses_a_folder_not_named_runs(tmp_path):
    params = OmegaConf.load(os.path.join(CONF_DIR, "reproduce.yaml")).hydra.sweeper.params
    assert [set(params[k].split(",")) for k in ("system", "noise", "model")] == [set(SYSTEMS), set(NOISES),
                                                                                 set(PAPER_MODELS)]
    proc = cli("experiments.reproduce", f"hydra.sweep.dir={tmp_path}/grid", "system=pendulum", *SMALL)
    assert proc.returncode == 2 and proc.stderr.strip().count("\n") == 0
    assert "a grid's runs go in OUT/runs" in proc.stderr and not (tmp_path / "grid").exists()


def test_predict_round_trips_the_runs_own_test_set(grid, tmp_path):
    run_dir = grid / "runs" / "pendulum_20db_tcblran"
    results = json.loads((run_dir / "results.json").read_text())
    dataset = run_lib.build_dataset(config_lib.to_config(results["config"]))
    np.savez(tmp_path / "in.npz", y0=dataset.eval_y[:, 0], u=dataset.eval_u)
    proc = cli("experiments.predict", f"run_dir={run_dir}", f"input={tmp_path / 'in.npz'}",
               f"output={tmp_path / 'out.npz'}")
    assert proc.returncode == 0, proc.stderr
    with np.load(tmp_path / "out.npz") as out:
        y, y_mean = out["y"], out["y_mean"]
    assert y.shape == (2, 30, 250, 64) and y_mean.shape == (30, 250, 64)
    errors, _ = eval_lib.trajectory_errors(y, dataset.eval_y[None], dataset.state_basis)
    expected = np.array([s["per_ic"] for s in results["evaluation"]["per_seed"]])
    np.testing.assert_allclose(errors, expected, rtol=1e-6)


def test_predict_refuses_bad_input(grid, tmp_path):
    run_dir = grid / "runs" / "pendulum_clean_blran"
    np.savez(tmp_path / "bad.npz", y0=np.zeros((3, 5)), u=np.zeros((3, 10, 1)))
    proc = cli("experiments.predict", f"run_dir={run_dir}", f"input={tmp_path / 'bad.npz'}",
               f"output={tmp_path / 'out.npz'}")
    assert proc.returncode == 2 and "y0: 5 channels" in proc.stderr
    assert not (tmp_path / "out.npz").exists()


@pytest.mark.slow  # CI's budget: tests/test_episodes.py and examples/own_data.py train on files by default
def test_from_file_trains_and_evaluates_on_the_files_test_arrays(tmp_path):
    rng = np.random.default_rng(0)
    system = vdp()
    import jax

    u = np.asarray(random_control(jax.random.key(3), 199, 1, u_max=0.15))
    x = simulate(system, [1.0, 0.0], u, 0.1)
    ics = x[-4:]
    tu = rng.uniform(-0.15, 0.15, (4, 49, 1))
    tx = simulate(system, ics, tu, 0.1)
    path = tmp_path / "traj.npz"
    np.savez(path, y=x, u=u, dt=0.1, test_y0=ics, test_u=tu, test_y=tx)
    out = tmp_path / "run"
    proc = cli("experiments.run", "system=from_file", f"data.path={path}", *SMALL, "train.epochs=20",
               "train.batch_size=32", "model.k_m=8", f"hydra.run.dir={out}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads((out / "results.json").read_text())
    assert results["data"]["obs_dim"] == 2 and results["data"]["n_train"] == 200
    per_seed = results["evaluation"]["per_seed"]
    assert len(per_seed) == 2 and all(len(s["per_ic"]) == 4 for s in per_seed)
    assert all(np.isfinite(s["mean"]) for s in per_seed)


def test_ablation_chooses_on_validation_only(grid):
    proc = cli("experiments.ablate", f"out={grid}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    table = json.loads((grid / "ablation.json").read_text())
    assert len(table) == 4
    for entry in table.values():
        medians = {k: v["validation"]["median"] for k, v in entry["options"].items()}
        assert entry["chosen"] == min(medians, key=lambda k: medians[k])
        assert set(entry["test"]) == {"chosen", "paper"}
    paper = table["pendulum/clean/tcblran"]["test"]["paper"]
    results = json.loads((grid / "runs" / "pendulum_clean_tcblran" / "results.json").read_text())
    assert abs(paper["median"] - results["evaluation"]["summary"]["median"]) < 1e-9  # the same test set
    assert (grid / "ablation.md").exists()


@pytest.mark.slow  # CI's budget: run before resolving
def test_data_seed_report_reads_the_grid(grid, tmp_path):
    out = tmp_path / "seeds"
    proc = cli("experiments.data_seeds", f"out={out}", f"grids=[{grid}]")
    assert proc.returncode == 0, proc.stderr[-3000:]
    table = json.loads((tmp_path / "seeds.json").read_text())["table"]
    assert set(table) == {"pendulum/clean", "pendulum/20db"}
    row = table["pendulum/20db"]["variants"]["tcblran"]["0"]
    results = json.loads((grid / "runs" / "pendulum_20db_tcblran" / "results.json").read_text())
    assert row["test"]["mean"] == results["evaluation"]["summary"]["mean"]
    # the validation median, recomputed here from the run's own predictions on the validation split
    model = loading.load_run(str(grid / "runs" / "pendulum_20db_tcblran"))
    val = run_lib.build_dataset(config_lib.to_config(results["config"]), split="validation")
    y_hat = eval_lib.predict(model.spec, model.params, model.scaler, val.eval_y[:, 0], val.eval_u)
    errors, _ = eval_lib.trajectory_errors(y_hat, val.eval_y[None], val.state_basis)
    kept = ~np.array([s["diverged"] for s in results["evaluation"]["per_seed"]])
    np.testing.assert_allclose(row["validation"]["none"], np.median(errors[kept]), rtol=1e-6)
    md = (tmp_path / "seeds.md").read_text()
    assert "| pendulum/20db |" in md and "(1 data seed)" in md and "dmdc" in md


def test_the_reproduction_table_has_a_column_for_a_variant_beside_the_papers_models():
    from tcblran_studies.report import summary_table

    row = {"mean": 0.5, "median": 0.4, "seed_mean_std": 0.1, "nonfinite": 0, "diverged_seeds": 0, "seeds": 3}
    table = {"pendulum/clean": {"models": {"classical_ft": row, "tcblran": row}, "peers": {"edmdc": row}}}
    header = summary_table(table).splitlines()[0]
    assert header == "| setting | tcblran | classical_ft | edmdc |"
