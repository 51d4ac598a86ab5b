"""Grids over several data seeds: validation scores that choose, test scores reported once.

Every finished run under the given grid folders (each holding `runs/*/results.json`) is grouped
by setting, variant and data seed; the variant is the model name plus any data, length or training
option (`tcblran_plus+traj4`: four training trajectories; `tcblran+steps2400`: 2400 optimiser steps;
`tcblran+tc50`: consistency term from epoch 50; `tcblran+expm`: exact latent step). Per setting and
variant:

- validation (the split that chooses): the median error of the paper's rollout over seeds x ICs,
  and of the seed-median ensemble, per data seed;
- test (reported, never used to choose): the headline mean and median error, their spread over
  data seeds, the std of the model-seed means, diverged seeds and non-finite rollouts;
- the classical peers of the same data, and the training time.
"""

from __future__ import annotations

import os

import numpy as np

from tcblran_studies import ablation
from tcblran_jax import config as config_lib
from tcblran_jax import run as run_lib
from tcblran_studies import report

PAPER_VARIANTS = ("blran", "tcblran")


def variant(results: dict) -> str:
    """The model name, plus `+trajN` for N training trajectories, `+stepsK` for `train.steps=K`,
    `+tcE` for `model.tc_start_epoch=E` and `+expm` for the exact latent step."""
    c, m = results["config"], results["config"]["model"]
    n, steps = c["data"].get("train_trajectories", 1), c["train"].get("steps")
    tc_start, step = m.get("tc_start_epoch", 0), m.get("discretization", "euler")
    return (m["name"] + ("" if n == 1 else f"+traj{n}") + ("" if steps is None else f"+steps{steps}")
            + ("" if tc_start == 0 else f"+tc{tc_start}") + ("" if step == "euler" else f"+{step}"))


def collect(grid_dirs) -> dict:
    """`{(system, noise, variant): {data_seed: results}}`; one run per key and data seed."""
    runs: dict = {}
    for grid in grid_dirs:
        for r in report.read_runs(os.path.join(grid, "runs")):
            c = r["config"]
            key, seed = (c["system"]["name"], c["noise"]["name"], variant(r)), int(c["data"]["seed"])
            if seed in runs.get(key, {}):
                raise ValueError(f"two runs of {'/'.join(key)} with data seed {seed}: "
                                 f"{runs[key][seed]['run_dir']} and {r['run_dir']}")
            runs.setdefault(key, {})[seed] = r
    return runs


def validation_scores(run_dir: str) -> dict:
    """Validation medians of the paper rollout per seed (`none`) and of the seed-median ensemble."""
    spec, params, _, results = run_lib.load_run(run_dir)
    cfg = config_lib.to_config(results["config"])
    diverged = ablation.diverged_seeds(results)
    val = run_lib.build_dataset(cfg, split="validation")
    y_hat = ablation.predict_split(spec, params, val, reencode_every=None)
    return {how: float(np.median(ablation.option_errors(y_hat, diverged, val, how))) for how in ("none", "median")}


def summarize(runs: dict, *, log=print) -> dict:
    """Per setting and variant: per-data-seed validation and test rows, and the peers per data seed."""
    table: dict = {}
    for (system, noise, name), by_seed in sorted(runs.items()):
        entry = table.setdefault(f"{system}/{noise}", {"variants": {}, "peers": {}})
        rows = {}
        for seed, r in sorted(by_seed.items()):
            peers = {peer: {k: p["summary"][k] for k in ("mean", "median", "nonfinite")}
                     for peer, p in r.get("peers", {}).items()}
            rows[seed] = {"validation": validation_scores(r["run_dir"]), "test": report.model_row(r),
                          "train_s": report.train_seconds(r["run_dir"]), "peers": peers}
            if "+traj" not in name:  # the table's peers: those of the paper's data (one trajectory)
                for peer, p in peers.items():
                    entry["peers"].setdefault(peer, {})[seed] = p
            log(f"{system}/{noise}/{name} data seed {seed}: validation {rows[seed]['validation']}")
        entry["variants"][name] = {str(s): row for s, row in rows.items()}
    return table


def _agg(values) -> tuple[float, float, float] | None:
    v = np.array([np.inf if x is None else x for x in values], np.float64)
    return None if v.size == 0 else (float(np.mean(v)), float(np.min(v)), float(np.max(v)))


def _fmt(agg) -> str:
    return "-" if agg is None else f"{agg[0]:.3g} [{agg[1]:.3g}, {agg[2]:.3g}]"


def _seeds(rows: dict) -> str:
    return "" if len(rows) == 3 else f" ({len(rows)} data seed{'s' if len(rows) != 1 else ''})"


def validation_table(table: dict) -> str:
    """Validation medians: per seed, mean [min, max] over data seeds / seed-median ensemble, mean."""
    names = sorted({n for e in table.values() for n in e["variants"]}, key=lambda n: (n not in PAPER_VARIANTS, n))
    lines = ["| setting | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for key in report.sorted_settings(table):
        cells = []
        for n in names:
            rows = table[key]["variants"].get(n)
            if not rows:
                cells.append("-")
                continue
            per_seed = _agg([r["validation"]["none"] for r in rows.values()])
            ens = _agg([r["validation"]["median"] for r in rows.values()])
            cells.append(f"{_fmt(per_seed)} / {ens[0]:.3g}{_seeds(rows)}")
        lines.append(f"| {key} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def test_table(table: dict, variants=("blran", "tcblran", "tcblran_plus")) -> str:
    """Test headline errors: mean [min, max] over data seeds / mean of the medians, (± std of the
    model-seed means), diverged seeds and non-finite rollouts summed over data seeds."""
    lines = ["| setting | " + " | ".join(variants) + " |", "|---|" + "---|" * len(variants)]
    for key in report.sorted_settings(table):
        cells = []
        for n in variants:
            rows = table[key]["variants"].get(n, {})
            if not rows:
                cells.append("-")
                continue
            t = [r["test"] for r in rows.values()]
            div, inf = sum(x["diverged_seeds"] for x in t), sum(x["nonfinite"] for x in t)
            cells.append(f"{_fmt(_agg([x['mean'] for x in t]))} / {_agg([x['median'] for x in t])[0]:.3g}"
                         f" (±{np.mean([x['seed_mean_std'] for x in t]):.2g})" + _seeds(rows)
                         + (f", {div} div." if div else "") + (f", {inf} inf" if inf else ""))
        lines.append(f"| {key} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def peers_table(table: dict) -> str:
    """Test errors of the classical peers of the paper's data: mean [min, max] over data seeds."""
    peers = sorted({p for e in table.values() for p in e["peers"]})
    lines = ["| setting | " + " | ".join(peers) + " |", "|---|" + "---|" * len(peers)]
    for key in report.sorted_settings(table):
        cells = []
        for p in peers:
            rows = table[key]["peers"].get(p, {})
            cells.append("-" if not rows else _fmt(_agg([x["mean"] for x in rows.values()])) + _seeds(rows))
        lines.append(f"| {key} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def train_time_line(table: dict) -> str:
    """Training seconds per variant, summed over settings and data seeds."""
    totals: dict = {}
    for e in table.values():
        for n, rows in e["variants"].items():
            for r in rows.values():
                if r["train_s"] is not None:
                    totals[n] = totals.get(n, 0.0) + r["train_s"]
    return "Training time (summed over settings and data seeds): " + ", ".join(
        f"{n} {s:.0f} s" for n, s in sorted(totals.items())) + "."
