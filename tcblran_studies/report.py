"""The reproduction report: the grid's runs -> `summary.json`, `summary.md` and the paper's figures."""

from __future__ import annotations

import glob
import json
import os
import platform
import time

import numpy as np
from hydra.experimental.callback import Callback

from tcblran_jax import atomic
from tcblran_jax import run as run_lib
from tcblran_jax.cli import invocation, refuse_bad_input
from tcblran_jax.config import ConfigError
from tcblran_jax.loading import load_run
from tcblran_studies.grid import MODELS, NOISES, SYSTEMS
from tcblran_studies.machine import cpu_model
from tcblran_studies.tables import fmt, markdown_table, mean_median


def read_runs(runs_dir: str) -> list[dict]:
    """The `results.json` of every finished run under `runs_dir`, each with its `run_dir`."""
    runs = []
    for path in sorted(glob.glob(os.path.join(runs_dir, "*", "results.json"))):
        with open(path) as f:
            runs.append(json.load(f) | {"run_dir": os.path.dirname(path)})
    return runs


def train_seconds(run_dir: str) -> float:
    """The seconds of training behind a finished run (`train_s` of its `timing.json`)."""
    with open(os.path.join(run_dir, run_lib.TIMING)) as f:
        return float(json.load(f)["train_s"])


def load_runs(runs_dir: str) -> dict:
    """`{(system, noise, model): results}` for every finished run under `runs_dir`."""
    return {(r["config"]["system"]["name"], r["config"]["noise"]["name"], r["config"]["model"]["name"]): r
            for r in read_runs(runs_dir)}


def _errors(results: dict) -> np.ndarray:
    """Per-IC errors of the seeds that did not diverge, flat (None -> inf)."""
    return np.array([np.inf if v is None else v for s in results["evaluation"]["per_seed"]
                     if not s["diverged"] for v in s["per_ic"]], np.float64)


def model_row(results: dict) -> dict:
    """A run's headline test errors, std of the seed means, diverged seeds and non-finite rollouts."""
    ev = results["evaluation"]
    head = ev.get("headline", ev["summary"])
    return {
        "mean": head["mean"], "median": head["median"],
        "seed_mean_std": ev["seed_means"]["std"], "nonfinite": head["nonfinite"],
        "diverged_seeds": ev["num_diverged_seeds"], "seeds": len(ev["per_seed"]),
    }


def summarize_runs(runs: dict) -> dict:
    """The table: per (system, noise), each model's and each peer's mean and median error."""
    table = {}
    for (system, noise, model), r in runs.items():
        if "evaluation" not in r:
            continue
        entry = table.setdefault(f"{system}/{noise}", {"system": system, "noise": noise, "models": {}, "peers": {}})
        entry["models"][model] = model_row(r)
        for name, p in r.get("peers", {}).items():
            entry["peers"][name] = {"mean": p["summary"]["mean"], "median": p["summary"]["median"]}
    return table


def _index(options: tuple, value: str) -> int:
    return options.index(value) if value in options else len(options)


def sorted_settings(keys) -> list[str]:
    """`system/noise` keys in the paper's order (systems, then noise levels; unknown ones last)."""
    rank = lambda k: (_index(SYSTEMS, k.split("/")[0]), _index(NOISES, k.split("/")[1]), k)
    return sorted(keys, key=rank)


def _model_cell(r: dict | None) -> str:
    """`mean / median (± std of the seed means)`, with the diverged seeds and non-finite rollouts."""
    if r is None:
        return "-"
    return (f"{mean_median(r)} (±{fmt(r['seed_mean_std'])})"
            + (f", {r['diverged_seeds']} div." if r["diverged_seeds"] else "")
            + (f", {r['nonfinite']} inf" if r["nonfinite"] else ""))


def summary_table(table: dict) -> str:
    """Mean / median error per setting; the model columns add the std of the seed means."""
    peers = sorted({p for e in table.values() for p in e["peers"]})
    found = {m for e in table.values() for m in e["models"]}
    models = [m for m in MODELS if m in found] + sorted(found - set(MODELS))  # the paper's, then variants
    rows = []
    for key in sorted_settings(table):
        e = table[key]
        rows.append([key, *(_model_cell(e["models"].get(m)) for m in models),
                     *(mean_median(e["peers"][p]) if p in e["peers"] else "-" for p in peers)])
    return markdown_table(["setting", *models, *peers], rows)


def machine() -> dict:
    import jax

    return {"cpu": cpu_model(), "cores": os.cpu_count(), "backend": jax.default_backend(),
            "devices": len(jax.devices()), "jax": jax.__version__, "python": platform.python_version()}


def figures(runs: dict, fig_dir: str, allowed_targets=()) -> list[str]:
    """Box plots per system (paper Figs. 2, 4, 5), error vs time (Fig. 3), one trajectory per system."""
    from tcblran_studies import plots

    written = []
    errors, peers = {}, {}
    for (system, noise, model), r in runs.items():
        if "evaluation" in r:
            errors.setdefault(system, {}).setdefault(noise, {})[model] = _errors(r)
            peers.setdefault(system, {})[noise] = {k: v["summary"]["median"] for k, v in r.get("peers", {}).items()
                                                   if v["summary"]["median"] is not None}
    if errors:
        written += plots.error_boxplots(errors, os.path.join(fig_dir, "error_boxplots"), peers=peers)
    for system in {k[0] for k in runs}:
        curves = {f"{model} ({noise})": runs[(system, noise, model)]["evaluation"]["error_vs_time"]
                  for noise in NOISES for model in MODELS if "evaluation" in runs.get((system, noise, model), {})}
        if curves:
            dt = next(r["data"]["dt"] for k, r in runs.items() if k[0] == system)
            written += plots.error_vs_time(curves, dt, os.path.join(fig_dir, f"error_vs_time_{system}"),
                                           title=f"{system}: relative error vs time")
        written += _trajectory_figure(runs, system, fig_dir, allowed_targets)
    return written


def _trajectory_figure(runs: dict, system: str, fig_dir: str, allowed_targets=()) -> list[str]:
    """Prediction vs truth for the first evaluation IC, each model trained on clean data."""
    from tcblran_jax import evaluate as eval_lib
    from tcblran_studies import plots

    chosen = [(m, runs[(system, "clean", m)]) for m in MODELS if (system, "clean", m) in runs]
    if not chosen:
        return []
    dataset = run_lib.rebuild_dataset(chosen[0][1], allowed_targets=allowed_targets)
    if dataset.eval_y is None:
        return []
    basis = dataset.state_basis
    preds = {}
    for model, r in chosen:
        m = load_run(r["run_dir"])
        y_hat = eval_lib.predict(m.spec, m.params, m.scaler, dataset.eval_y[:1, 0], dataset.eval_u[:1],
                                 reencode_every=r["config"]["model"]["reencode_every"])
        kept = [s for s in range(y_hat.shape[0]) if not r["evaluation"]["per_seed"][s]["diverged"]] or [0]
        preds[f"{model} (seed median)"] = np.median(y_hat[kept, 0], axis=0) @ basis
    t = dataset.dt * np.arange(dataset.eval_y.shape[1])
    return plots.trajectory_plot(t, dataset.eval_y[0] @ basis, preds, os.path.join(fig_dir, f"trajectory_{system}"),
                                 title=f"{system}: one test IC, clean training data")


def write_report(out_dir: str, *, wall_s: float | None = None, command: str = "", allowed_targets=()) -> tuple[dict, str]:
    """Aggregate `out_dir/runs/*` into `out_dir/summary.{json,md}` and `out_dir/figures/`; the
    summary and its Markdown."""
    runs = load_runs(os.path.join(out_dir, "runs"))
    table = summarize_runs(runs)
    fig_paths = figures(runs, os.path.join(out_dir, "figures"), allowed_targets)
    train_s = float(sum(train_seconds(r["run_dir"]) for r in runs.values()))
    summary = {"command": command, "wall_s": wall_s, "train_s": train_s, "machine": machine(), "table": table,
               "figures": [os.path.relpath(p, out_dir) for p in fig_paths]}
    atomic.write_json_atomic(os.path.join(out_dir, "summary.json"), summary)
    md = ["# Reproduction summary\n", f"Command: `{command}`  ", f"Machine: {summary['machine']}  ",
          f"Wall time of this command: {fmt(wall_s)} s (runs it found finished are only re-evaluated); "
          f"training behind the runs, summed: {fmt(train_s)} s\n",
          "Time-averaged relative error over the evaluation ICs x seeds, `mean / median (± std of the seed means)`;",
          "seeds that diverged in training are excluded and counted.\n", summary_table(table), ""]
    text = "\n".join(md) + "\n"
    atomic.write_atomic(os.path.join(out_dir, "summary.md"), text)
    return summary, text


def report_dir(sweep_dir: str) -> str:
    """The folder a grid's summary goes to: the parent of its sweep folder, which must be `OUT/runs`."""
    if os.path.basename(os.path.normpath(sweep_dir)) != "runs":
        raise ConfigError(f"hydra.sweep.dir={sweep_dir}: a grid's runs go in OUT/runs (its summary in OUT)")
    return os.path.dirname(os.path.normpath(sweep_dir)) or "."


class WriteReport(Callback):
    """`experiments.reproduce`'s Hydra callback: after the sweep, `write_report` of its folder.

    It runs in the process that launched the sweep, for any launcher (joblib, submitit, Ray).
    """

    @refuse_bad_input
    def on_multirun_start(self, config, **kwargs) -> None:
        report_dir(config.hydra.sweep.dir)  # a bad folder is refused before any training
        self._t0 = time.perf_counter()

    def on_multirun_end(self, config, **kwargs) -> None:
        overrides = list(config.hydra.overrides.task)
        targets = tuple(o.partition("=")[2] for o in overrides if o.lstrip("+").startswith("system._target_="))
        out = report_dir(config.hydra.sweep.dir)
        summary, text = write_report(out, wall_s=time.perf_counter() - self._t0, allowed_targets=targets,
                                     command=invocation("experiments.reproduce"))
        print(text)
        print(f"wrote {out}/summary.json, {out}/summary.md and {len(summary['figures'])} figure files")
