"""The data-seed report: grouping of runs by variant and data seed, and aggregation over data seeds."""

import json

import numpy as np
import pytest

from tcblran_studies import data_seeds


def _write_run(root, name, model, seed, experiment=None):
    run = root / "runs" / name
    run.mkdir(parents=True)
    config = {"system": {"name": "vdp"}, "noise": {"name": "clean"}, "model": {"name": model},
              "data": {"seed": seed}, "experiment": experiment}
    (run / "results.json").write_text(json.dumps({"config": config}))
    return run


def test_runs_are_grouped_by_variant_and_data_seed(tmp_path):
    _write_run(tmp_path / "a", "x", "tcblran", 0)
    _write_run(tmp_path / "b", "x", "tcblran", 1)
    _write_run(tmp_path / "b", "y", "tcblran_plus", 1, experiment="traj4")
    _write_run(tmp_path / "b", "z", "tcblran", 1, experiment="steps2400")
    _write_run(tmp_path / "b", "t", "tcblran", 1, experiment="tc50")
    runs = data_seeds.collect([tmp_path / "a", tmp_path / "b"])
    assert set(runs) == {("vdp", "clean", "tcblran"), ("vdp", "clean", "tcblran_plus+traj4"),
                         ("vdp", "clean", "tcblran+steps2400"), ("vdp", "clean", "tcblran+tc50")}
    assert sorted(runs[("vdp", "clean", "tcblran")]) == [0, 1]
    _write_run(tmp_path / "c", "x", "tcblran", 1)
    with pytest.raises(ValueError, match="two runs of vdp/clean/tcblran with data seed 1"):
        data_seeds.collect([tmp_path / "b", tmp_path / "c"])


def _row(val, mean, median, std, div=0, inf=0):
    return {"validation": {"none": val, "median": val / 2}, "train_s": 10.0,
            "test": {"mean": mean, "median": median, "seed_mean_std": std, "diverged_seeds": div, "nonfinite": inf}}


def test_tables_aggregate_over_the_data_seeds():
    rows = {"0": _row(0.2, 0.3, 0.25, 0.01), "1": _row(0.4, 0.5, 0.35, 0.03, div=1), "2": _row(0.3, 0.1, 0.15, 0.02, inf=2)}
    table = {"vdp/clean": {"variants": {"tcblran": rows, "blran": {"0": _row(0.9, 0.9, 0.9, 0.1)}},
                           "peers": {"dmdc": {"0": {"mean": 1.0, "median": 1.0, "nonfinite": 0},
                                              "1": {"mean": 3.0, "median": 3.0, "nonfinite": 0}}}}}
    val = data_seeds.validation_table(table)
    assert f"| vdp/clean | 0.9 [0.9, 0.9] / 0.45 (1 data seed) | 0.3 [0.2, 0.4] / {np.mean([0.1, 0.2, 0.15]):.3g} |" in val
    test = data_seeds.test_table(table)
    assert f"0.3 [0.1, 0.5] / {np.mean([0.25, 0.35, 0.15]):.3g} (±0.02), 1 div., 2 inf" in test
    assert "| vdp/clean | 2 [1, 3] (2 data seeds) |" in data_seeds.peers_table(table)
    assert "blran 10 s, tcblran 30 s" in data_seeds.train_time_line(table)


def test_the_beyond_command_reports_every_grid_it_trains():
    from experiments import beyond

    steps = beyond.commands()
    sweep_dirs = [a.removeprefix("hydra.sweep.dir=") for s in steps for a in s if a.startswith("hydra.sweep.dir=")]
    trained = {d.removesuffix("/runs") for d in sweep_dirs}
    report = steps[-1]
    assert report[:2] == ["experiments.data_seeds", "out=results/data_seeds"]
    grids = set(report[2].removeprefix("grids=[").removesuffix("]").split(","))
    # every grid over data seeds (not the option_stab / steps2400 grids of seed 0) is in the report
    assert {g for g in trained if "data_seed" in g or "traj" in g} | {"results/tcblran_plus"} <= grids
    assert "results" in grids and any("data.seed=2" in s for s in steps)
