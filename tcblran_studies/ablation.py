"""Evaluation-time options chosen on validation trajectories only, then scored once on the test set.

For every finished run of the grid, each option (re-encoding period r, ensemble over the seeds)
is scored on the validation split (a second trajectory with its own inputs, disjoint from the
test set); the option with the lowest validation median per setting is then scored on the test
split. The test set is never used to choose.
"""

from __future__ import annotations

import numpy as np

from tcblran_jax import config as config_lib
from tcblran_jax import evaluate as eval_lib
from tcblran_jax import run as run_lib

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


def ablate_run(run_dir: str) -> dict:
    """Validation scores of every option for one run, the chosen option, and its test score."""
    spec, params, _, results = run_lib.load_run(run_dir)
    cfg = config_lib.to_config(results["config"])
    diverged = diverged_seeds(results)
    validation = run_lib.build_dataset(cfg, split="validation")
    options = {}
    for r in REENCODE:
        y_hat = predict_split(spec, params, validation, r)  # one rollout per r serves every ensemble choice
        for how in ENSEMBLES:
            options[f"r={r or 'inf'},{how}"] = {"reencode_every": r, "ensemble": how,
                                                "validation": _score(option_errors(y_hat, diverged, validation, how))}
    rank = lambda k: (options[k]["validation"]["median"] is None, options[k]["validation"]["median"] or 0.0)
    chosen = min(options, key=rank)
    test = run_lib.build_dataset(cfg, split="test")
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


STANDARD_PEERS = ("dmdc", "edmdc", "bilinear_edmd")
RELIFT_PEERS = ("edmdc_relift", "bilinear_edmd_relift")


def recommended_table(runs: dict) -> str:
    """Test errors per setting: BLRAN, tcBLRAN (paper), tcBLRAN + seed-median ensemble, best peers."""
    fmt = lambda s: "n/a" if s["mean"] is None else f"{s['mean']:.3g} / {s['median']:.3g}" + (
        f" ({s['nonfinite']} inf)" if s["nonfinite"] else "")
    lines = ["| setting | BLRAN | tcBLRAN (paper) | tcBLRAN + seed-median ensemble | best standard peer | best re-lifting peer |",
             "|---|---|---|---|---|---|"]
    for system in ("pendulum", "vdp", "duffing"):
        for noise in ("clean", "20db"):
            bl, tc = runs.get((system, noise, "blran")), runs.get((system, noise, "tcblran"))
            if bl is None or tc is None:
                continue
            def best(names):
                peers = {k: v["summary"] for k, v in tc.get("peers", {}).items() if k in names}
                if not peers:
                    return "-"
                k = min(peers, key=lambda k: np.inf if peers[k]["median"] is None else peers[k]["median"])
                return f"{k}: {fmt(peers[k])}"
            lines.append(f"| {system}/{noise} | {fmt(bl['evaluation']['summary'])} | {fmt(tc['evaluation']['summary'])} | "
                         f"{fmt(tc['evaluation']['ensemble']['median']['summary'])} | {best(STANDARD_PEERS)} | {best(RELIFT_PEERS)} |")
    return "\n".join(lines)


def compare_training_options(base: dict, options: dict[str, dict]) -> str:
    """Validation medians of retrained option grids against the paper's runs (per seed / ensemble).

    `base` and each `options[name]` are `ablation.json` tables; only runs present in both are compared.
    """
    lines = ["| run | option | validation median, per seed: paper -> option | seed-median ensemble: paper -> option |",
             "|---|---|---|---|"]
    for name, table in options.items():
        for key in sorted(set(base) & set(table)):
            b, o = base[key]["options"], table[key]["options"]
            cells = [f"{b[k]['validation']['median']:.3g} -> {o[k]['validation']['median']:.3g}"
                     for k in ("r=inf,none", "r=inf,median")]
            lines.append(f"| {key} | {name} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)
