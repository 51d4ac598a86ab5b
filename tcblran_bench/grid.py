"""The paper grid: projected cell by cell from measured step classes, or measured end to end."""

from __future__ import annotations

import glob
import json
import os
import subprocess
import sys
import tempfile

import jax
import numpy as np

from tcblran_bench.instruments import read_text, timed
from tcblran_bench.real_loop import num_chunks
from tcblran_bench.settings import REPO, Setting, compose
from tcblran_jax import evaluate as eval_lib
from tcblran_jax import model as model_lib
from tcblran_jax import run as run_lib
from tcblran_jax import train as train_lib
from tcblran_jax import trainer as trainer_lib
from tcblran_studies.grid import NOISES, PAPER_MODELS, SYSTEMS

GRID = tuple((s, n, m) for s in SYSTEMS for n in NOISES for m in PAPER_MODELS)  # what reproduce runs


def shape_key(step_cfg: train_lib.StepConfig) -> str:
    """What fixes a train step's cost: model shapes, batch, batches per epoch and horizons."""
    s, w = step_cfg.spec, step_cfg.weights
    return (f"obs{s.obs_dim}-in{s.input_dim}-lat{s.latent_dim}-h{s.hidden}x{s.depth}-{s.discretization.value}"
            f"-b{step_cfg.batch_size}x{step_cfg.num_blocks}-km{w.k_m}-ktm{w.k_tm}")


def step_classes(settings: dict, steps: dict, runs: dict) -> dict:
    """`{shape key: per-step, compile, per-chunk and per-run seconds}` of the measured settings.

    From the real run where there is one, else from the chunk at the grid's seed count.
    """
    classes = {}
    for name, setting in settings.items():
        run = runs.get(name)
        if run is not None:
            entry = {"step_s": run["train_s"] / run["steps"], "compile_s": run["compile_s"] + run["other_compile_s"],
                     "per_chunk_s": run["rest_s"] / run["chunks"], "results_s": run["results_s"],
                     "source": f"real run of {name}"}
        else:
            row = next((r for r in steps[name]["rows"] if r["seeds"] == setting.cfg.train.seeds), None)
            if row is None:
                continue
            entry = {"step_s": row["vmapped"]["median_ms"] / 1e3, "compile_s": row["vmapped"]["compile_s"],
                     "per_chunk_s": 0.0, "results_s": 0.0, "source": f"chunk of {name} (no loop overhead)"}
        classes[shape_key(setting.step_cfg)] = entry | {"setting": name}
    return classes


def evaluate_timed(setting: Setting, params, diverged) -> dict:
    """Wall seconds of the evaluation and of the classical peers, called as `train_and_evaluate` calls them."""
    _, eval_s = timed(eval_lib.evaluate, setting.step_cfg.spec, params, setting.dataset, diverged,
                      reencode_every=setting.cfg.model.reencode_every)
    _, peers_s = timed(eval_lib.evaluate_peers, setting.dataset, setting.cfg.peers)
    return {"eval_s": eval_s, "peers_s": peers_s}


def grid_cell(system: str, noise: str, model: str, overrides) -> dict:
    """One grid cell's data build, evaluation and peers wall times, in a grid run's order.

    The evaluation scores seed 0's initial parameters repeated `train.seeds` times: the same cost
    as scoring trained ones, without training or compiling the state init for every cell.
    """
    cfg = compose([f"system={system}", f"noise={noise}", f"model={model}", *overrides])
    dataset, data_s = timed(run_lib.build_dataset, cfg)
    step_cfg = run_lib.step_config(cfg, dataset)
    setting = Setting(f"{system}_{noise}_{model}", cfg, dataset, step_cfg)
    params = model_lib.init_params(step_cfg.spec, jax.random.key(cfg.train.seed))  # eager: no per-cell compile
    stacked = jax.tree.map(lambda x: np.repeat(np.asarray(x)[None], cfg.train.seeds, axis=0), params)
    evals = evaluate_timed(setting, stacked, np.zeros(cfg.train.seeds, bool))
    epochs = trainer_lib.num_epochs(cfg, step_cfg.num_blocks)
    return {
        "cell": setting.name, "key": shape_key(step_cfg), "compile_key": repr(train_lib.compile_key(step_cfg)),
        "seeds": cfg.train.seeds, "epochs": epochs,
        "steps": epochs * step_cfg.num_blocks, "chunks": num_chunks(cfg.run, epochs),
        "data_s": data_s, **evals,
    }


def project_cell(cell: dict, classes: dict, compiled: bool = False) -> dict:
    """A cell's projected wall: data + compiles + steps x step time + loop rest + eval + peers + results.

    `compiled`: an earlier cell of the process had the same `train.compile_key`, so no compile.
    """
    c = classes.get(cell["key"])
    if c is None:
        return cell | {"class": None, "total_s": None}
    parts = {"compile_s": 0.0 if compiled else c["compile_s"], "train_s": cell["steps"] * c["step_s"],
             "loop_rest_s": cell["chunks"] * c["per_chunk_s"], "results_s": c["results_s"]}
    total = sum(parts.values()) + cell["data_s"] + cell["eval_s"] + cell["peers_s"]
    return cell | parts | {"class": c["setting"], "total_s": total}


def startup_seconds() -> float:
    """Wall seconds of a fresh process importing the run entry point (JAX, Hydra, the package)."""
    _, wall = timed(subprocess.run, [sys.executable, "-c", "import experiments.run"], cwd=REPO,
                    check=True, capture_output=True)
    return wall


def project_grid(classes: dict, overrides) -> dict:
    """The projected wall of the 12-cell paper grid, each cell's data, eval and peers measured."""
    jax.clear_caches()  # one fresh process runs the cells in this order
    cells, seen = [], set()
    for c in GRID:
        cell = grid_cell(*c, overrides)
        cells.append(project_cell(cell, classes, compiled=cell["compile_key"] in seen))
        seen.add(cell["compile_key"])
    startup = startup_seconds()
    missing = [c["cell"] for c in cells if c["total_s"] is None]
    total = startup + sum(c["total_s"] for c in cells if c["total_s"] is not None)
    return {"cells": cells, "classes": classes, "startup_s": startup, "total_s": total, "complete": not missing,
            "unprojected": missing, "models": sum(c["seeds"] for c in cells)}


def measure_grid(overrides) -> dict:
    """Run `python -m experiments.reproduce` into a temporary folder and time it (with its runs' timings)."""
    with tempfile.TemporaryDirectory(prefix="tcblran-grid-") as tmp:
        command = [sys.executable, "-m", "experiments.reproduce", f"hydra.sweep.dir={tmp}/runs", *overrides]
        with open(os.path.join(tmp, "reproduce.log"), "w") as log:
            proc, wall = timed(subprocess.run, command, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
        paths = sorted(glob.glob(os.path.join(tmp, "runs", "*", run_lib.TIMING)))
        timings = [json.loads(read_text(p)) for p in paths]
        tail = read_text(os.path.join(tmp, "reproduce.log"))[-2000:] if proc.returncode else ""
    sums = {k: sum(t[k] for t in timings) for k in ("data_s", "compile_s", "train_s", "eval_s", "peers_s")}
    return {"wall_s": wall, "returncode": proc.returncode, "runs": len(timings), "sums": sums,
            "other_s": wall - sum(sums.values()), "log_tail": tail}
