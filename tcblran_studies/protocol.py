"""The fidelity protocol: options chosen on validation data of some data seeds, reported once on others.

Written down before any of its runs (docs/fidelity.md):

- **Selection.** Every candidate (overrides on `model=tcblran_plus`) is trained on the data seeds
  `SELECT_SEEDS` in both regimes and scored on validation trajectories only (`data.split=validation`:
  a second trajectory with its own inputs; no test number of these seeds exists).
- **The rule (`choose`).** A cell is a (system, noise, regime). Its score for a candidate is the
  median over the selection data seeds of the seed-median ensemble's median validation error. A
  candidate beats the base where the geometric mean over the cells of its score ratio to the base
  is below `MARGIN` and its score is lower in at least half of the cells. The global candidates
  compete over every cell of every system; the best that beats the base is chosen, else the base.
  The stability radius competes per system, over that system's cells, and only where the base is
  chosen (its other combinations are not trained).
- **Report.** BLRAN, tcBLRAN and the chosen configuration are trained on the disjoint data seeds
  `REPORT_SEEDS` in both regimes and scored once on the test split, beside every classical peer.
"""

from __future__ import annotations

import math
import os
import shlex
import subprocess
import sys

import numpy as np

from tcblran_jax import atomic
from tcblran_jax.config import ConfigError
from tcblran_studies import report
from tcblran_studies.tables import fmt, markdown_table

SELECT_SEEDS = (0, 1, 2, 3, 4)
REPORT_SEEDS = (5, 6, 7, 8, 9)
REGIMES = {  # name -> overrides; the second starts elsewhere (Duffing: the other well) under smaller inputs
    "paper": (),
    "shifted": ("system.x0=[-0.5,0.3]", "system.u_max=0.1"),
}
BASE = "tcblran_plus"
GLOBAL = {  # candidate -> overrides on model=tcblran_plus; compete over every cell
    BASE: (),
    "no_stab": ("model.gamma_stab=0.0",),  # tcBLRAN with the seed-median ensemble
    "ed": ("+experiment=ed",),  # encode-decode consistency on the rollout latents (model.gamma_ed=1)
    # added after the first selection and report (docs/fidelity.md §6), under the same rule:
    "ema": ("+experiment=ema",),  # evaluate a moving average of the parameters (train.ema_decay=0.99)
    "steps2400": ("+experiment=steps2400",),  # 4x longer training (2400 optimiser steps; VdP: 1x)
}
PER_SYSTEM = {  # compete per system, against the base
    "radius_0.9": ("model.stab_radius=0.9",),
    "radius_1.1": ("model.stab_radius=1.1",),
}
CANDIDATES = GLOBAL | PER_SYSTEM
REPORTED = {"blran": ("model=blran",), "tcblran": ("model=tcblran",)}  # beside the chosen configuration
MARGIN = 0.97  # a candidate must lower the geometric-mean score by more than 3 %
PROTOCOL = "protocol"  # the report's file stem
CHOICE = "choice.json"  # beside the chosen configuration's report runs: what they were trained with


def check_seeds(select, report_seeds) -> None:
    """Refuse too few, repeated or shared data seeds (one line)."""
    if len(set(select)) < 5 or len(set(report_seeds)) < 5:
        raise ConfigError(f"the protocol needs at least 5 selection and 5 report data seeds, got {list(select)} "
                         f"and {list(report_seeds)}")
    if set(select) & set(report_seeds):
        raise ConfigError(f"data seeds {sorted(set(select) & set(report_seeds))} are both selection and report seeds")


def run_dir(out: str, stage: str, name: str, regime: str) -> str:
    return os.path.join(out, stage, name, regime)


def sweep(out: str, stage: str, name: str, regime: str, systems, noises, seeds, model_overrides, split: str,
          extra=()) -> list[str]:
    """The Hydra multirun of one (stage, configuration, regime) over systems, noises and data seeds."""
    return [sys.executable, "-m", "experiments.run", "-m", f"system={','.join(systems)}", f"noise={','.join(noises)}",
            f"data.seed={','.join(map(str, seeds))}", f"data.split={split}", "run.resume=true",
            f"hydra.sweep.dir={run_dir(out, stage, name, regime)}",
            "hydra.sweep.subdir='${system.name}_${noise_label:${noise.snr_db}}_seed${data.seed}'",
            *model_overrides, *REGIMES[regime], *extra]


def finished(out: str, stage: str, name: str, regime: str, systems, noises, seeds) -> bool:
    """Whether every run of the sweep has its results (a resumed protocol skips it)."""
    root = run_dir(out, stage, name, regime)
    return all(os.path.exists(os.path.join(root, f"{system}_{n}_seed{s}", "results.json"))
               for system in systems for n in noises for s in seeds)


def run_sweeps(out: str, stage: str, configs: dict, systems, noises, seeds, split: str, extra=(), log=print) -> None:
    """Every sweep of a stage that is not finished yet: one per (configuration, regime, group of
    systems sharing its overrides), over the group's systems that still lack a run (a finished
    run would only be re-evaluated)."""
    for name, per_system in configs.items():
        groups: dict = {}
        for system in systems:
            groups.setdefault(tuple(per_system[system]), []).append(system)
        for regime in REGIMES:
            for overrides, systems_sharing in groups.items():
                group = [s for s in systems_sharing if not finished(out, stage, name, regime, [s], noises, seeds)]
                if not group:
                    continue
                command = sweep(out, stage, name, regime, group, noises, seeds, overrides, split, extra)
                log("$ " + shlex.join(command))
                if subprocess.call(command) != 0:
                    raise RuntimeError(f"the {stage} sweep {name}/{regime}/{','.join(group)} failed; rerun to resume it")


def ensemble_median(results: dict) -> float:
    """The seed-median ensemble's median error of a run (inf where undefined)."""
    value = results["evaluation"]["ensemble"]["median"]["summary"]["median"]
    return math.inf if value is None else float(value)


def read_stage(out: str, stage: str) -> dict:
    """`{(name, system, noise, regime): {data_seed: results}}` of a stage's finished runs."""
    runs: dict = {}
    for name in sorted(os.listdir(os.path.join(out, stage))) if os.path.isdir(os.path.join(out, stage)) else []:
        for regime in REGIMES:
            for r in report.read_runs(run_dir(out, stage, name, regime)):
                c = r["config"]
                key = (name, c["system"]["name"], c["noise"]["name"], regime)
                runs.setdefault(key, {})[int(c["data"]["seed"])] = r
    return runs


def selection_scores(runs: dict) -> dict:
    """`{system: {candidate: {"noise/regime": score}}}`: medians over data seeds of the validation scores."""
    scores: dict = {}
    for (name, system, noise, regime), by_seed in runs.items():
        values = [ensemble_median(r) for r in by_seed.values()]
        scores.setdefault(system, {}).setdefault(name, {})[f"{noise}/{regime}"] = float(np.median(values))  # inf: undefined
    return scores


def compare(candidate: dict, base: dict) -> dict:
    """Geometric-mean score ratio of a candidate to the base over their common cells, the share of
    cells where it is lower, and whether it beats the base under the rule."""
    cells = sorted(set(candidate) & set(base))
    ratios = np.array([candidate[c] / base[c] for c in cells])
    gmean = float(np.exp(np.mean(np.log(ratios)))) if cells else math.inf
    lower = float(np.mean(ratios < 1)) if cells else 0.0
    return {"cells": len(cells), "gmean_ratio": gmean, "lower_share": lower,
            "beats_base": bool(cells) and gmean < MARGIN and lower >= 0.5}


def choose(scores: dict) -> dict:
    """The rule: `{"global": {...}, "per_system": {system: {"name", "overrides", ...}}}`."""
    cells = lambda name: {f"{s}/{c}": v for s, by in scores.items() for c, v in by.get(name, {}).items()}
    global_cmp = {name: compare(cells(name), cells(BASE)) for name in GLOBAL if name != BASE and cells(name)}
    winners = sorted((c["gmean_ratio"], name) for name, c in global_cmp.items() if c["beats_base"])
    chosen = winners[0][1] if winners else BASE
    per_system = {}
    for system, by in scores.items():
        name, cmp = chosen, {}
        if chosen == BASE:
            cmp = {n: compare(by[n], by[BASE]) for n in PER_SYSTEM if n in by and BASE in by}
            best = sorted((c["gmean_ratio"], n) for n, c in cmp.items() if c["beats_base"])
            name = best[0][1] if best else BASE
        per_system[system] = {"name": name, "overrides": list(GLOBAL.get(chosen, ()) + PER_SYSTEM.get(name, ())),
                              "compared": cmp}
    return {"global": {"name": chosen, "compared": global_cmp}, "per_system": per_system}


def model_overrides(name: str, systems) -> dict:
    """`{system: overrides}` of a candidate (all on model=tcblran_plus)."""
    return {s: ("model=tcblran_plus", *CANDIDATES[name]) for s in systems}


def report_configs(choice: dict, systems) -> dict:
    """The report stage's configurations: BLRAN, tcBLRAN and the chosen one (per system)."""
    configs = {name: {s: overrides for s in systems} for name, overrides in REPORTED.items()}
    configs["chosen"] = {s: ("model=tcblran_plus", *choice["per_system"][s]["overrides"]) for s in systems}
    return configs


def record_choice(out: str, chosen: dict) -> None:
    """Write the chosen configuration (`{system: overrides}`) beside its report runs, or refuse one
    that differs from what those runs were trained with: a resumed report never mixes two choices."""
    folder = os.path.join(out, "report", "chosen")
    path = os.path.join(folder, CHOICE)
    want = {system: list(overrides) for system, overrides in chosen.items()}
    if os.path.exists(path):
        have = atomic.read_json(path)
        changed = sorted(s for s in want if s in have and have[s] != want[s])
        if changed:
            raise ConfigError(f"{path} records another chosen configuration for {changed}; move {folder} away to "
                              "report the new choice")
        want = have | want
    os.makedirs(folder, exist_ok=True)
    atomic.write_json_atomic(path, want)


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _stats(values) -> dict:
    """Mean, median, min and max over data seeds; an undefined error (a diverged rollout) counts as
    infinite, so it moves the median by one place and makes the mean undefined (None)."""
    v = np.array([math.inf if x is None else x for x in values], np.float64)
    return {"mean": _finite(np.mean(v)), "median": _finite(np.median(v)), "min": _finite(np.min(v)),
            "max": _finite(np.max(v)), "data_seeds": int(v.size), "nonfinite": int(np.sum(~np.isfinite(v)))}


def report_table(runs: dict) -> dict:
    """Per cell "system/noise/regime": each configuration's test errors over the report data seeds
    (per model seed: the mean and median over seeds x ICs, and the std of the seed means; the
    seed-median ensemble's median) and every classical peer's."""
    table: dict = {}
    for (name, system, noise, regime), by_seed in sorted(runs.items()):
        entry = table.setdefault(f"{system}/{noise}/{regime}", {"models": {}, "peers": {}})
        rows = list(by_seed.values())
        entry["models"][name] = {
            "mean": _stats([r["evaluation"]["summary"]["mean"] for r in rows]),
            "median": _stats([r["evaluation"]["summary"]["median"] for r in rows]),
            "seed_mean_std": float(np.mean([report.model_row(r)["seed_mean_std"] for r in rows])),
            "ensemble_median": _stats([ensemble_median(r) for r in rows]),
        }
        if name == "chosen":
            for peer in rows[0].get("peers", {}):
                entry["peers"][peer] = {k: _stats([r["peers"][peer]["summary"][k] for r in rows]) for k in ("mean", "median")}
    return table


def wins(table: dict, stat: str) -> dict:
    """In how many cells the chosen configuration's ensemble median error is below each other
    configuration's and each peer's median error, both taken as `stat` ("mean" or "median") over
    the data seeds; an undefined value (a diverged rollout in the mean) loses."""
    inf = lambda x: math.inf if x is None else x
    out: dict = {}
    for entry in table.values():
        ours = inf(entry["models"]["chosen"]["ensemble_median"][stat])
        rivals = {n: m["ensemble_median"][stat] for n, m in entry["models"].items() if n != "chosen"}
        rivals |= {n: p["median"][stat] for n, p in entry["peers"].items()}
        for n, v in rivals.items():
            out.setdefault(n, [0, 0])[0 if ours < inf(v) else 1] += 1
    return {n: {"wins": w, "losses": l} for n, (w, l) in sorted(out.items())}


def selection_text(scores: dict, choice: dict) -> str:
    cells = sorted({c for by in scores.values() for by_cell in by.values() for c in by_cell})
    names = [n for n in CANDIDATES if any(n in by for by in scores.values())]
    rows = [[f"{s}/{c}", *(fmt(scores[s].get(n, {}).get(c)) for n in names)] for s in scores for c in cells]
    glob = choice["global"]["compared"]
    lines = ["Validation score per cell (median over the selection data seeds of the seed-median ensemble's "
             "median error):", "", markdown_table(["cell", *names], rows), "",
             "Global candidates against the base: " + ("; ".join(
                 f"{n}: geometric-mean ratio {fmt(c['gmean_ratio'])}, lower in {100 * c['lower_share']:.0f} % "
                 f"of {c['cells']} cells{' (beats the base)' if c['beats_base'] else ''}" for n, c in glob.items()) or "none"),
             f"Chosen globally: **{choice['global']['name']}**. Per system: " + ", ".join(
                 f"{s} {p['name']}" for s, p in choice["per_system"].items()) + "."]
    return "\n".join(lines)


def report_text(table: dict) -> str:
    names = [n for n in ("chosen", *REPORTED) if any(n in e["models"] for e in table.values())]
    peers = sorted({p for e in table.values() for p in e["peers"]})
    cell = lambda s: "-" if s is None else f"{fmt(s['mean'])} [{fmt(s['min'])}, {fmt(s['max'])}]"
    rows = [[key, *(cell(e["models"].get(n, {}).get("ensemble_median")) for n in names),
             *(cell(e["models"].get(n, {}).get("mean")) for n in names),
             *(cell(e["peers"].get(p, {}).get("median")) for p in peers)] for key, e in table.items()]
    header = ["cell", *(f"{n} ens. median" for n in names), *(f"{n} per-seed mean" for n in names),
              *(f"{p} median" for p in peers)]
    return "\n".join(["Test errors on the report data seeds, mean [min, max] over data seeds:", "",
                      markdown_table(header, rows)])


def write(out: str, choice: dict, scores: dict, table: dict, command: str, select, report_seeds) -> str:
    """`out/protocol.json` and `out/protocol.md`; the markdown."""
    won = {stat: wins(table, stat) for stat in ("mean", "median")} if table else {}
    result = {"command": command, "select_seeds": list(select), "report_seeds": list(report_seeds),
              "regimes": {k: list(v) for k, v in REGIMES.items()}, "margin": MARGIN, "selection": scores,
              "choice": choice, "report": table, "wins": won}
    atomic.write_json_atomic(os.path.join(out, PROTOCOL + ".json"), atomic.finite_json(result))
    parts = [f"`{command}`", selection_text(scores, choice)]
    if table:
        parts += [report_text(table)] + [
            f"Cells where the chosen configuration's ensemble beats each rival ({stat} over data seeds, wins-losses): "
            + ", ".join(f"{n} {w['wins']}-{w['losses']}" for n, w in won[stat].items()) for stat in won]
    text = "\n\n".join(parts)
    atomic.write_atomic(os.path.join(out, PROTOCOL + ".md"), text + "\n")
    return text
