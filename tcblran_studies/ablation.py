"""Evaluation-time options chosen on validation trajectories only, then scored once on the test set.

For every finished run of the grid, each option (re-encoding period r, ensemble over the seeds)
is scored on the validation split (a second trajectory with its own inputs, disjoint from the
test set); the option with the lowest validation median per setting is then scored on the test
split. The test set is never used to choose.
"""

from __future__ import annotations

import json
import os

import numpy as np

from tcblran_jax import atomic
from tcblran_jax import evaluate as eval_lib
from tcblran_jax import run as run_lib
from tcblran_jax.loading import from_run, read_results
from tcblran_studies.grid import NOISES, SYSTEMS
from tcblran_studies.tables import fmt, markdown_table, mean_median

ABLATION = "ablation"  # the report's file stem in a grid folder

REENCODE = (None, 1, 2, 5, 10, 25)  # None: never (the paper)
ENSEMBLES = ("none", "mean", "median")


def predict_split(spec, params, dataset, reencode_every: int | None) -> np.ndarray:
    """The seeds' predictions `(S, N, K+1, n)` of a dataset's evaluation trajectories."""
    return eval_lib.predict(spec, params, dataset.scaler, dataset.eval_y[:, 0], dataset.eval_u,
                            reencode_every=reencode_every)


def diverged_seeds(results: dict) -> np.ndarray:
    """`(S,)` flags of the seeds a run's training marked diverged."""
    return np.array([s["diverged"] for s in results["evaluation"]["per_seed"]])


def option_errors(y_hat_S: np.ndarray, diverged, dataset, how: str) -> np.ndarray:
    """Per-trajectory errors of one option from the seeds' predictions `(S, N, K+1, n)`:
    `(kept seeds x N,)` for `none`, `(N,)` for an ensemble."""
    if how != "none":
        with np.errstate(all="ignore"):
            return eval_lib.trajectory_errors(eval_lib.ensemble(y_hat_S, diverged, how), dataset.eval_y,
                                              dataset.state_basis)[0]
    errors, _ = eval_lib.trajectory_errors(y_hat_S, dataset.eval_y[None], dataset.state_basis)
    kept = ~np.asarray(diverged, bool)
    return errors[kept].ravel() if kept.any() else errors.ravel()


def _score(errors: np.ndarray) -> dict:
    finite = errors[np.isfinite(errors)]
    return {"mean": float(finite.mean()) if finite.size else None,
            "median": float(np.median(errors)) if errors.size else None,
            "nonfinite": int(errors.size - finite.size)}


def ablate_run(run_dir: str, allowed_targets=()) -> dict:
    """Validation scores of every option for one run, the chosen option, and its test score."""
    results = read_results(run_dir)
    model = from_run(run_dir, results, allowed_targets)
    spec, params = model.spec, model.params
    diverged = diverged_seeds(results)
    validation = run_lib.rebuild_dataset(results, "validation", allowed_targets)
    options = {}
    for r in REENCODE:
        y_hat = predict_split(spec, params, validation, r)  # one rollout per r serves every ensemble choice
        for how in ENSEMBLES:
            options[f"r={r or 'inf'},{how}"] = {"reencode_every": r, "ensemble": how,
                                                "validation": _score(option_errors(y_hat, diverged, validation, how))}
    rank = lambda k: (options[k]["validation"]["median"] is None, options[k]["validation"]["median"] or 0.0)
    chosen = min(options, key=rank)
    test = run_lib.rebuild_dataset(results, "test", allowed_targets)
    pick = options[chosen]
    paper = "r=inf,none"
    return {
        "options": options,
        "chosen": chosen,
        "test": {
            "chosen": _score(option_errors(predict_split(spec, params, test, pick["reencode_every"]), diverged, test,
                                           pick["ensemble"])),
            "paper": _score(option_errors(predict_split(spec, params, test, None), diverged, test, "none")),
        },
        "paper_option": paper,
    }


def ablate_grid(runs: dict, *, allowed_targets=(), log=print) -> dict:
    """`ablate_run` of every run of `{(system, noise, model): results}`, keyed `system/noise/model`."""
    table = {}
    for (system, noise, model), r in sorted(runs.items()):
        key = f"{system}/{noise}/{model}"
        t = table[key] = ablate_run(r["run_dir"], allowed_targets)
        log(f"{key}: chosen {t['chosen']}; test median {fmt(t['test']['chosen']['median'])} "
            f"(paper rollout {fmt(t['test']['paper']['median'])})", flush=True)
    return table


def chosen_table(table: dict) -> str:
    """Per run: the option chosen on validation, its validation median, and both test scores."""
    rows = []
    for key, t in table.items():
        v = t["options"]
        rows.append([key, t["chosen"], f"{fmt(v[t['paper_option']]['validation']['median'])} -> "
                     f"{fmt(v[t['chosen']]['validation']['median'])}", mean_median(t["test"]["paper"]),
                     mean_median(t["test"]["chosen"])])
    return markdown_table(["run", "chosen on validation", "validation median: paper -> chosen",
                           "test mean / median: paper", "test mean / median: chosen"], rows)


STANDARD_PEERS = ("dmdc", "edmdc", "bilinear_edmd")
RELIFT_PEERS = ("edmdc_relift", "bilinear_edmd_relift")


def _score_cell(s: dict) -> str:
    """`mean / median`, with the non-finite rollouts."""
    if s["mean"] is None:
        return "n/a"
    return mean_median(s) + (f" ({s['nonfinite']} inf)" if s["nonfinite"] else "")


def _best_peer(results: dict, names) -> str:
    """The peer among `names` with the lowest median test error, and its score."""
    peers = {k: v["summary"] for k, v in results.get("peers", {}).items() if k in names}
    if not peers:
        return "-"
    k = min(peers, key=lambda k: np.inf if peers[k]["median"] is None else peers[k]["median"])
    return f"{k}: {_score_cell(peers[k])}"


def recommended_table(runs: dict) -> str:
    """Test errors per setting: BLRAN, tcBLRAN (paper), tcBLRAN + seed-median ensemble, best peers."""
    rows = []
    for system in SYSTEMS:
        for noise in NOISES:
            bl, tc = runs.get((system, noise, "blran")), runs.get((system, noise, "tcblran"))
            if bl is None or tc is None:
                continue
            rows.append([f"{system}/{noise}", _score_cell(bl["evaluation"]["summary"]),
                         _score_cell(tc["evaluation"]["summary"]),
                         _score_cell(tc["evaluation"]["ensemble"]["median"]["summary"]),
                         _best_peer(tc, STANDARD_PEERS), _best_peer(tc, RELIFT_PEERS)])
    return markdown_table(["setting", "BLRAN", "tcBLRAN (paper)", "tcBLRAN + seed-median ensemble",
                           "best standard peer", "best re-lifting peer"], rows)


def compare_training_options(base: dict, options: dict[str, dict]) -> str:
    """Validation medians of retrained option grids against the paper's runs (per seed / ensemble).

    `base` and each `options[name]` are `ablation.json` tables; only runs present in both are compared.
    """
    rows = []
    for name, table in options.items():
        for key in sorted(set(base) & set(table)):
            b, o = base[key]["options"], table[key]["options"]
            rows.append([key, name, *(f"{fmt(b[k]['validation']['median'])} -> {fmt(o[k]['validation']['median'])}"
                                      for k in ("r=inf,none", "r=inf,median"))])
    return markdown_table(["run", "option", "validation median, per seed: paper -> option",
                           "seed-median ensemble: paper -> option"], rows)


def read_tables(compare: dict[str, str]) -> dict[str, dict]:
    """`{name: the ablation.json table in folder}` of `{name: folder}`."""
    tables = {}
    for name, folder in compare.items():
        with open(os.path.join(folder, ABLATION + ".json")) as f:
            tables[name] = json.load(f)
    return tables


def write_report(out_dir: str, runs: dict, compare: dict[str, str], *, allowed_targets=(), log=print) -> str:
    """Ablate every run into `out_dir/ablation.{json,md}`; the markdown, with the option grids of
    `compare` (`{name: folder}`, each ablated first) compared on validation."""
    table = ablate_grid(runs, allowed_targets=allowed_targets, log=log)
    atomic.write_json_atomic(os.path.join(out_dir, ABLATION + ".json"), table)
    parts = [chosen_table(table), recommended_table(runs)]
    if compare:
        parts.append(compare_training_options(table, read_tables(compare)))
    text = "\n\n".join(parts)
    atomic.write_atomic(os.path.join(out_dir, ABLATION + ".md"), text + "\n")
    return text
