"""The fidelity protocol's written rule, on made-up scores, and its refusals (no training here)."""

import json

import pytest

from tcblran_studies import protocol

from tests.helpers import cli

CELLS = ("clean/paper", "20db/paper", "clean/shifted", "20db/shifted")


def _scores(**ratios):
    """Two systems; the base scores 1.0 in every cell, each candidate `ratio x` the base."""
    return {system: {"tcblran_plus": dict.fromkeys(CELLS, 1.0),
                     **{_candidate(name): dict(zip(CELLS, r)) for name, r in ratios.items()}}
            for system in ("pendulum", "duffing")}


def _candidate(keyword: str) -> str:
    """`radius_1_1` -> `radius_1.1` (a keyword cannot hold a dot)."""
    return "radius_" + keyword.removeprefix("radius_").replace("_", ".") if keyword.startswith("radius_") else keyword


def test_the_base_stays_unless_a_candidate_beats_it_by_the_margin():
    choice = protocol.choose(_scores(ed=(0.99, 0.99, 0.99, 0.99), no_stab=(1.2, 0.8, 1.0, 1.1)))
    assert choice["global"]["name"] == "tcblran_plus"
    assert choice["global"]["compared"]["ed"]["gmean_ratio"] == pytest.approx(0.99)
    assert not choice["global"]["compared"]["ed"]["beats_base"]  # 1 % is inside the 3 % margin


def test_the_best_global_candidate_that_beats_the_base_is_chosen_everywhere():
    choice = protocol.choose(_scores(ed=(0.9, 0.9, 0.9, 1.05), no_stab=(0.8, 0.8, 0.8, 0.8),
                                     radius_0_9=(0.5, 0.5, 0.5, 0.5)))
    assert choice["global"]["name"] == "no_stab"
    assert {p["name"] for p in choice["per_system"].values()} == {"no_stab"}  # the radius needs the base
    assert choice["per_system"]["pendulum"]["overrides"] == ["model.gamma_stab=0.0"]


def test_a_candidate_lower_on_average_but_in_fewer_than_half_of_the_cells_loses():
    choice = protocol.choose(_scores(ed=(0.2, 1.01, 1.01, 1.01)))
    assert choice["global"]["compared"]["ed"]["gmean_ratio"] < protocol.MARGIN
    assert choice["global"]["compared"]["ed"]["lower_share"] == 0.25
    assert choice["global"]["name"] == "tcblran_plus"


def test_the_stability_radius_is_chosen_per_system():
    scores = _scores(radius_1_1=(0.9, 0.9, 0.9, 0.9))
    scores["duffing"]["radius_1.1"] = dict.fromkeys(CELLS, 1.1)
    choice = protocol.choose(scores)
    assert choice["per_system"]["pendulum"] | {"compared": None} == {
        "name": "radius_1.1", "overrides": ["model.stab_radius=1.1"], "compared": None}
    assert choice["per_system"]["duffing"]["name"] == "tcblran_plus"


def test_seed_sets_must_be_large_enough_and_disjoint():
    protocol.check_seeds(range(5), range(5, 10))
    with pytest.raises(ValueError, match="at least 5"):
        protocol.check_seeds(range(3), range(5, 10))
    with pytest.raises(ValueError, match=r"data seeds \[4\] are both"):
        protocol.check_seeds(range(5), range(4, 9))


def test_a_report_never_mixes_two_chosen_configurations(tmp_path):
    protocol.record_choice(str(tmp_path), {"pendulum": ("model=tcblran_plus",)})
    protocol.record_choice(str(tmp_path), {"pendulum": ("model=tcblran_plus",), "duffing": ("model=tcblran_plus",)})
    with pytest.raises(ValueError, match=r"another chosen configuration for \['pendulum'\]; move .*chosen away"):
        protocol.record_choice(str(tmp_path), {"pendulum": ("model=tcblran_plus", "+experiment=ema")})
    recorded = json.loads((tmp_path / "report" / "chosen" / protocol.CHOICE).read_text())
    assert recorded == {"pendulum": ["model=tcblran_plus"], "duffing": ["model=tcblran_plus"]}


def test_a_resumed_stage_sweeps_only_the_systems_still_missing_runs(tmp_path, monkeypatch):
    for seed in (0, 1):
        run = tmp_path / "select" / "ed" / "paper" / f"pendulum_clean_seed{seed}"
        run.mkdir(parents=True)
        (run / "results.json").write_text("{}")
    commands = []
    monkeypatch.setattr(protocol.subprocess, "call", lambda command: commands.append(command) or 0)
    configs = {"ed": {"pendulum": ("+experiment=ed",), "duffing": ("+experiment=ed",)}}
    protocol.run_sweeps(str(tmp_path), "select", configs, ["pendulum", "duffing"], ["clean"], [0, 1], "validation",
                        log=lambda _: None)
    assert len(commands) == len(protocol.REGIMES)
    paper, *others = commands  # the paper regime has pendulum finished; the others have nothing yet
    assert "system=duffing" in paper and all("system=pendulum,duffing" in c for c in others)


@pytest.mark.slow
def test_the_command_chooses_reports_and_resumes(tmp_path):
    tiny = ["+debug=small", "train.epochs=2", "train.steps=null", "run.log_every=2", "run.checkpoint_every=2", "run.checkpoint_min_s=0"]
    args = [f"out={tmp_path}", "systems=[pendulum]", "noises=[clean]", f"train_overrides={json.dumps(tiny)}"]
    proc = cli("experiments.protocol", *args, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "\n$ " in proc.stdout  # it logs every sweep it starts
    result = json.loads((tmp_path / "protocol.json").read_text())
    assert result["select_seeds"] == [0, 1, 2, 3, 4] and result["report_seeds"] == [5, 6, 7, 8, 9]
    assert set(result["selection"]["pendulum"]) == set(protocol.CANDIDATES)
    assert set(result["report"]) == {"pendulum/clean/paper", "pendulum/clean/shifted"}
    for cell in result["report"].values():
        assert set(cell["models"]) == {"chosen", "blran", "tcblran"}
        assert cell["models"]["chosen"]["mean"]["data_seeds"] == 5 and "dmdc" in cell["peers"]
    shifted = json.loads(next((tmp_path / "report" / "chosen" / "shifted").glob("*_seed5/results.json")).read_text())
    assert shifted["config"]["system"]["x0"] == [-0.5, 0.3] and shifted["config"]["system"]["u_max"] == 0.1
    selected = json.loads((tmp_path / "select" / "ed" / "paper" / "pendulum_clean_seed0" / "results.json").read_text())
    assert selected["data"]["split"] == "validation" and selected["config"]["model"]["gamma_ed"] == 1.0
    assert result["command"].startswith("python -m experiments.protocol out=")
    proc = cli("experiments.protocol", *args)  # everything finished: only the report is rewritten
    assert proc.returncode == 0 and "\n$ " not in "\n" + proc.stdout, proc.stderr[-3000:]
    assert json.loads((tmp_path / "report" / "chosen" / protocol.CHOICE).read_text())["pendulum"][0] == "model=tcblran_plus"


@pytest.mark.parametrize("arg, message", [
    ("select_seeds=[0,x]", "select_seeds"),
    pytest.param("report_seeds=[1,2]", "at least 5", marks=pytest.mark.slow),  # CI's budget: one by default
    pytest.param("systems=[pendulum,foo]", "systems=['pendulum', 'foo']: expected one or more of", marks=pytest.mark.slow),
    pytest.param("noises=[]", "noises=[]: expected one or more of", marks=pytest.mark.slow),
])
def test_the_command_refuses_bad_seeds_and_systems(arg, message, tmp_path):
    proc = cli("experiments.protocol", arg, f"out={tmp_path / 'protocol'}")
    assert proc.returncode == 2 and proc.stderr.startswith("error: ") and message in proc.stderr
    assert proc.stderr.strip().count("\n") == 0
    assert not (tmp_path / "protocol").exists()
