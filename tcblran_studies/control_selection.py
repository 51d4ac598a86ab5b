"""Choosing the learned controller by a rule written before its runs (docs/control_learning.md).

The candidates (conf/experiment variants on `model=tcblran`, and the base tcBLRAN) are trained by
the control grid on a data seed disjoint from the report's, with `data.split=validation`, and
studied with `control.split=validation`: nothing of the test trajectories, nor of the report's
data seed, is seen.

- A cell is a (regime, task, system, noise): 24 of them.
- A candidate's score in a cell is its per-seed controller's median error relative to no control
  (over initial states and model seeds), divided by EDMDc-MPC's in the same cell (fitted on the same
  training data): below 1 it controls better than EDMDc.
- Its overall score is the geometric mean of that ratio over the cells. The candidate with the
  lowest overall score is chosen; where another is within `MARGIN` (1 %) of it, the one with the
  lower validation prediction error (the geometric mean over the training settings of the
  seed-median ensemble's median error) is chosen. An undefined cell (a blown-up loop) scores inf.
"""

from __future__ import annotations

import glob
import json
import math
import os

import numpy as np

from tcblran_jax import atomic
from tcblran_studies.control_choice import CHOSEN  # a candidate studied with control.choose=true: its runs are its model's
from tcblran_studies.tables import fmt, markdown_table

CANDIDATES = ("classical_ft", "classical_b", "classical_xcorr", "classical_lstsq", "tcblran_h20")  # conf/experiment
BASE = "tcblran"  # competes too
ANCHOR = "edmdc"
MARGIN = 0.01
RESULTS = "selection"  # the files' stem: selection.json, selection.md


def _geometric_mean(values) -> float:
    values = np.asarray(list(values), np.float64)
    if values.size == 0 or not np.all(np.isfinite(values)) or np.any(values <= 0):
        return math.inf
    return float(np.exp(np.mean(np.log(values))))


def cell_ratios(summary: dict) -> dict:
    """`{candidate: {cell: ratio to EDMDc}}` from a control grid's summary (`control_summary.json`)."""
    ratios: dict = {}
    for cell, row in summary["settings"].items():
        methods = row["methods"]
        anchor = methods[ANCHOR]["relative_to_none"]["median"]
        for name, m in methods.items():
            if name in ("none", "oracle", "edmdc", "bilinear_edmd") or name.endswith(("_median", "_mean")):
                continue
            value = m["relative_to_none"]["median"]
            ratio = math.inf if value is None or anchor is None or anchor <= 0 else value / anchor
            ratios.setdefault(name, {})[cell] = ratio
    return ratios


def prediction_errors(out: str) -> dict:
    """`{candidate: {setting: validation error}}`: each run's seed-median ensemble median error."""
    errors: dict = {}
    for path in sorted(glob.glob(os.path.join(out, "*", "runs", "*", "results.json"))):
        with open(path) as f:
            r = json.load(f)
        c, regime = r["config"], os.path.basename(os.path.dirname(os.path.dirname(os.path.dirname(path))))
        value = r["evaluation"]["ensemble"]["median"]["summary"]["median"]
        setting = f"{regime}/{c['system']['name']}/{c['noise']['name']}"
        errors.setdefault(c["model"]["name"], {})[setting] = math.inf if value is None else float(value)
    return errors


def choose(ratios: dict, errors: dict) -> dict:
    """The rule: every candidate's overall score and prediction error, the ranking and the choice."""
    cells = sorted({cell for per in ratios.values() for cell in per})
    scores = {name: _geometric_mean(per.get(cell, math.inf) for cell in cells) for name, per in ratios.items()}
    runs = {name: errors.get(name, errors.get(name.removesuffix(CHOSEN), {})) for name in ratios}
    prediction = {name: _geometric_mean(runs[name].values()) for name in ratios}
    ranked = sorted(scores, key=lambda n: (scores[n], prediction[n]))
    best = ranked[0]
    close = [n for n in ranked if scores[n] <= scores[best] * (1 + MARGIN)]
    chosen = min(close, key=lambda n: (prediction[n], scores[n]))
    return {"cells": cells, "scores": scores, "prediction": prediction, "ranked": ranked, "within_margin": close,
            "chosen": chosen,
            "cells_better_than_edmdc": {n: sum(ratios[n].get(c, math.inf) < 1 for c in cells) for n in ratios}}


def write(out: str, command: str) -> tuple[dict, str]:
    """Apply the rule to the grid in `out`; write `out/selection.{json,md}`; the choice and its Markdown."""
    with open(os.path.join(out, "control_summary.json")) as f:
        summary = json.load(f)
    ratios = cell_ratios(summary)
    choice = choose(ratios, prediction_errors(out)) | {"command": command, "ratios": ratios}
    atomic.write_json_atomic(os.path.join(out, f"{RESULTS}.json"), atomic.finite_json(choice))
    header = ["candidate", "score (geometric mean of ratio to EDMDc)", "cells better than EDMDc",
              "validation prediction error"]
    rows = [[n, choice["scores"][n], f"{choice['cells_better_than_edmdc'][n]} of {len(choice['cells'])}",
             choice["prediction"][n]] for n in choice["ranked"]]
    cells = markdown_table(["cell", *choice["ranked"]],
                           [[c, *(ratios[n].get(c) for n in choice["ranked"])] for c in choice["cells"]])
    text = (f"# Choosing the learned controller\n\n`{command}`\n\nChosen: **{choice['chosen']}** "
            f"(within {fmt(100 * MARGIN)} %: {', '.join(choice['within_margin'])}).\n\n"
            f"{markdown_table(header, rows)}\n\nPer cell, the ratio to EDMDc-MPC's median error relative to no "
            f"control (below 1: better than EDMDc):\n\n{cells}\n")
    atomic.write_atomic(os.path.join(out, f"{RESULTS}.md"), text)
    return choice, text
