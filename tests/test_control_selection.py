"""The control selection's rule: the geometric mean of each candidate's ratio to EDMDc-MPC over the
cells, the lowest chosen, the validation prediction error deciding within the margin."""

import math

import pytest

from tcblran_studies import control_selection as selection


def _summary(cells: dict) -> dict:
    """A control grid summary of `{cell: {controller: median error relative to none}}`."""
    return {"settings": {cell: {"methods": {name: {"relative_to_none": {"median": v}} for name, v in row.items()}}
                         for cell, row in cells.items()}}


def test_the_lowest_geometric_mean_ratio_to_edmdc_is_chosen_and_prediction_breaks_near_ties():
    summary = _summary({
        "paper/pendulum/clean/track": {"none": 1.0, "oracle": 0.1, "edmdc": 0.5, "a": 0.25, "b": 1.0, "c": 0.26,
                                       "a_median": 0.01},
        "paper/pendulum/clean/regulate": {"none": 1.0, "oracle": 0.1, "edmdc": 0.4, "a": 0.8, "b": 0.2, "c": 0.8},
    })
    ratios = selection.cell_ratios(summary)
    assert set(ratios) == {"a", "b", "c"}  # anchors and ensembles do not compete
    assert ratios["a"] == {"paper/pendulum/clean/track": 0.5, "paper/pendulum/clean/regulate": 2.0}
    errors = {"a": {"paper/pendulum/clean": 0.3}, "b": {"paper/pendulum/clean": 0.2}, "c": {"paper/pendulum/clean": 0.1}}
    choice = selection.choose(ratios, errors)
    assert choice["scores"]["a"] == pytest.approx(1.0) and choice["scores"]["b"] == pytest.approx(1.0)
    assert choice["scores"]["c"] == pytest.approx(math.sqrt(0.52 * 2.0))
    assert set(choice["within_margin"]) == {"a", "b"} and choice["chosen"] == "b"  # the tie: b predicts better
    assert choice["cells_better_than_edmdc"] == {"a": 1, "b": 1, "c": 1}
    ratios["b"]["paper/pendulum/clean/track"] = math.inf  # a blown-up loop loses
    assert selection.choose(ratios, errors)["chosen"] == "a"


def test_the_choice_is_written_as_strict_json_where_a_cell_is_undefined(tmp_path):
    import json

    summary = _summary({"paper/vdp/clean/track": {"none": 1.0, "edmdc": 0.5, "a": 0.25, "b": None}})
    (tmp_path / "control_summary.json").write_text(json.dumps(summary))
    choice, text = selection.write(str(tmp_path), "python -m experiments.control_selection")
    written = json.loads((tmp_path / "selection.json").read_text())  # strict JSON: no Infinity
    assert choice["scores"]["b"] == math.inf and written["scores"]["b"] is None and written["chosen"] == "a"
    assert "Chosen: **a**" in text


def _chosen_study(out, cell: str, model: str, test_median: float, validation) -> None:
    """A chosen study's `control.json` in `out`: its test score and its choice's validation errors."""
    import json
    import os

    regime, system, noise, task = cell.split("/")
    score = {"error": {"median": test_median}, "relative_to_none": {"median": test_median}, "bound_violations": 0}
    study = {"run": {"system": system, "noise": noise, "experiment": model}, "regime": regime, "task": task,
             "mpc": {}, "num_ics": 10, "steps": 249, "wall_s": 1.0,
             "methods": {"none": score | {"relative_to_none": {"median": 1.0}}, f"{model}_chosen": score},
             "choice": {"validation_relative_to_none": validation}}
    folder = os.path.join(out, regime, "control", f"{model}_{system}_{noise}_{task}_chosen")
    os.makedirs(folder)
    with open(os.path.join(folder, "control.json"), "w") as f:
        json.dump(study, f)


def test_the_pick_takes_the_chosen_controller_whose_own_validation_loops_scored_lower(tmp_path):
    import numpy as np

    from tcblran_studies import control_grid

    ft = [[0.6, 0.5, 0.7], [0.4, 0.9, 0.9], [0.8, 0.2, None]]  # per seed, per blend; None: a blown-up loop
    ls = [[0.45, 0.5, 0.5], [0.3, 0.6, 0.5], [0.9, 0.9, 0.9]]
    reference = lambda rows: np.median(np.nanmin(np.array(rows, dtype=float), axis=1))  # noqa: E731
    assert reference(ft) == pytest.approx(0.4) and reference(ls) == pytest.approx(0.45)
    _chosen_study(tmp_path, "paper/vdp/clean/track", "ft", 0.9, ft)  # worse on test, better on validation
    _chosen_study(tmp_path, "paper/vdp/clean/track", "ls", 0.1, ls)
    _chosen_study(tmp_path, "paper/vdp/clean/regulate", "ft", 0.7, [[0.5]])  # a tie: the first variant named
    _chosen_study(tmp_path, "paper/vdp/clean/regulate", "ls", 0.6, [[0.5]])
    _chosen_study(tmp_path, "control_data/vdp/clean/track", "ft", 0.3, [[0.5]])  # only one of them studied here
    rows = control_grid.pick(control_grid.summary(str(tmp_path)), ["ft", "ls"])
    assert rows["paper/vdp/clean/track"]["choice_scores"] == {"ft_chosen": pytest.approx(reference(ft)),
                                                              "ls_chosen": pytest.approx(reference(ls))}
    picked = {cell: (row["methods"]["picked"]["picked"], row["methods"]["picked"]["relative_to_none"]["median"])
              for cell, row in rows.items()}
    assert picked == {"paper/vdp/clean/track": ("ft_chosen", 0.9), "paper/vdp/clean/regulate": ("ft_chosen", 0.7),
                      "control_data/vdp/clean/track": ("ft_chosen", 0.3)}
    assert "picked" not in control_grid.pick(control_grid.summary(str(tmp_path)), ["other"])["paper/vdp/clean/track"]["methods"]
    assert selection.cell_ratios({"settings": {c: r | {"methods": r["methods"] | {"edmdc": r["methods"]["none"]}}
                                               for c, r in rows.items()}})["picked"]["paper/vdp/clean/track"] == 0.9
