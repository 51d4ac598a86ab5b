"""Grids over several data seeds: validation scores that choose, test scores reported once.

Every finished run under the given grid folders (each holding `runs/*/results.json`) is grouped
by setting, variant and data seed; the variant is the model name plus the named study variant the
run belongs to (`+experiment=NAME`, `conf/experiment/NAME.yaml`): `tcblran_plus+traj4` (four
training trajectories), `tcblran+steps2400` (2400 optimiser steps), `tcblran+tc50` (consistency
term from epoch 50). Per setting and variant:

- validation (the split that chooses): the median error of the paper's rollout over seeds x ICs,
  and of the seed-median ensemble, per data seed;
- test (reported, never used to choose): the headline mean and median error, their spread over
  data seeds, the std of the model-seed means, diverged seeds and non-finite rollouts;
- the classical peers of the same data, and the training time.
"""

from __future__ import annotations

import os

import numpy as np

from tcblran_jax import atomic
from tcblran_jax import run as run_lib
from tcblran_jax.loading import from_run, read_results
from tcblran_studies import ablation, report
from tcblran_studies.grid import MODELS, PAPER_MODELS
from tcblran_studies.tables import fmt, markdown_table

DATA_SEEDS = 3  # cells with another count are marked


def variant(results: dict) -> str:
    """The model name, plus `+NAME` for a run of the study variant `+experiment=NAME`."""
    c = results["config"]
    return c["model"]["name"] + ("" if c["experiment"] is None else f"+{c['experiment']}")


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


def validation_scores(run_dir: str, allowed_targets=()) -> dict:
    """Validation medians of the paper rollout per seed (`none`) and of the seed-median ensemble."""
    results = read_results(run_dir)
    model = from_run(run_dir, results, allowed_targets)
    spec, params = model.spec, model.params
    diverged = ablation.diverged_seeds(results)
    val = run_lib.rebuild_dataset(results, "validation", allowed_targets)
    y_hat = ablation.predict_split(spec, params, val, reencode_every=None)
    return {how: float(np.median(ablation.option_errors(y_hat, diverged, val, how))) for how in ("none", "median")}


def summarize(runs: dict, *, allowed_targets=(), log=print) -> dict:
    """Per setting and variant: per-data-seed validation and test rows, and the peers per data seed."""
    table: dict = {}
    for (system, noise, name), by_seed in sorted(runs.items()):
        entry = table.setdefault(f"{system}/{noise}", {"variants": {}, "peers": {}})
        rows = {}
        for seed, r in sorted(by_seed.items()):
            peers = {peer: {k: p["summary"][k] for k in ("mean", "median", "nonfinite")}
                     for peer, p in r.get("peers", {}).items()}
            rows[seed] = {"validation": validation_scores(r["run_dir"], allowed_targets), "test": report.model_row(r),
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


def _spread(agg) -> str:
    """`mean [min, max]`."""
    return "-" if agg is None else f"{fmt(agg[0])} [{fmt(agg[1])}, {fmt(agg[2])}]"


def _seeds(rows: dict) -> str:
    return "" if len(rows) == DATA_SEEDS else f" ({len(rows)} data seed{'s' if len(rows) != 1 else ''})"


def _table(table: dict, group: str, columns, cell) -> str:
    """One row per setting; in each column, `cell(rows)` of that column's per-data-seed rows in
    `entry[group]` (`-` where it has none)."""
    cells = lambda entry: ["-" if not entry[group].get(c) else cell(entry[group][c]) for c in columns]
    return markdown_table(["setting", *columns], [[key, *cells(table[key])] for key in report.sorted_settings(table)])


def _validation_cell(rows: dict) -> str:
    ens = _agg([r["validation"]["median"] for r in rows.values()])
    return f"{_spread(_agg([r['validation']['none'] for r in rows.values()]))} / {fmt(ens[0])}{_seeds(rows)}"


def validation_table(table: dict) -> str:
    """Validation medians: per seed, mean [min, max] over data seeds / seed-median ensemble, mean."""
    names = sorted({n for e in table.values() for n in e["variants"]}, key=lambda n: (n not in PAPER_MODELS, n))
    return _table(table, "variants", names, _validation_cell)


def _test_cell(rows: dict) -> str:
    t = [r["test"] for r in rows.values()]
    div, inf = sum(x["diverged_seeds"] for x in t), sum(x["nonfinite"] for x in t)
    return (f"{_spread(_agg([x['mean'] for x in t]))} / {fmt(_agg([x['median'] for x in t])[0])}"
            f" (±{fmt(np.mean([x['seed_mean_std'] for x in t]), 2)})" + _seeds(rows)
            + (f", {div} div." if div else "") + (f", {inf} inf" if inf else ""))


def test_table(table: dict, variants=MODELS) -> str:
    """Test headline errors: mean [min, max] over data seeds / mean of the medians, (± std of the
    model-seed means), diverged seeds and non-finite rollouts summed over data seeds."""
    return _table(table, "variants", variants, _test_cell)


def _peer_cell(rows: dict) -> str:
    return _spread(_agg([x["mean"] for x in rows.values()])) + _seeds(rows)


def peers_table(table: dict) -> str:
    """Test errors of the classical peers of the paper's data: mean [min, max] over data seeds."""
    return _table(table, "peers", sorted({p for e in table.values() for p in e["peers"]}), _peer_cell)


def train_time_line(table: dict) -> str:
    """Training seconds per variant, summed over settings and data seeds."""
    totals: dict = {}
    for e in table.values():
        for n, rows in e["variants"].items():
            totals[n] = totals.get(n, 0.0) + sum(r["train_s"] for r in rows.values())
    return "Training time (summed over settings and data seeds): " + ", ".join(
        f"{n} {fmt(s, 0, fixed=True)} s" for n, s in sorted(totals.items())) + "."


def report_text(table: dict) -> str:
    """The markdown report: validation, test and peer tables, and the training time."""
    return "\n".join([
        "Validation medians (per seed / seed-median ensemble), mean [min, max] over data seeds:", "",
        validation_table(table), "",
        "Test errors, mean [min, max] over data seeds / mean of the medians (± std of the model-seed means):", "",
        test_table(table), "", "Test errors of the classical peers, mean [min, max] over data seeds:", "",
        peers_table(table), "", train_time_line(table), ""])


def write_report(out: str, grids, runs: dict, *, allowed_targets=(), log=print) -> str:
    """Summarize `runs` (from `collect(grids)`) into `out.json` and `out.md`; the markdown."""
    table = summarize(runs, allowed_targets=allowed_targets, log=log)
    atomic.write_json_atomic(out + ".json", {"grids": list(grids), "table": table})
    text = report_text(table)
    atomic.write_atomic(out + ".md", text)
    return text
