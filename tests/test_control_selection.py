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
