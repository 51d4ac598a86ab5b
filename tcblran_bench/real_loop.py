"""The real training loop and the default run, each in a fresh process, split by the trainer's own
phase timings."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile

from omegaconf import OmegaConf

from tcblran_bench.instruments import read_text, timed
from tcblran_bench.settings import Plan, REPO, Setting, with_train
from tcblran_jax import config as config_lib
from tcblran_jax import run as run_lib
from tcblran_jax import trainer as trainer_lib


def num_chunks(r: config_lib.RunConfig, epochs: int) -> int:
    """How many chunks (compiled calls) `trainer.train` makes over `epochs` from 0."""
    return -(-epochs // r.log_every)


RUN_IN_SUBPROCESS = """
import experiments, json, sys, jax
from tcblran_jax import config, run
traced = len(sys.argv) > 3
if traced:  # a jax.profiler trace into sys.argv[3], the Python tracer off
    options = jax.profiler.ProfileOptions()
    options.python_tracer_level = 0
    jax.profiler.start_trace(sys.argv[3], profiler_options=options)
run.train_and_evaluate(config.to_config(json.load(open(sys.argv[1]))), sys.argv[2])
if traced:
    jax.profiler.stop_trace()
"""


def timed_run(cfg: config_lib.Config, trace_dir: str | None = None) -> tuple[dict, float]:
    """`run_lib.train_and_evaluate` of `cfg` in a fresh process (as a user runs it; inside this
    one, after the step measurements, VdP trained 20 % slower), into a temporary folder, cold
    (this process's environment has the persistent cache off), traced into `trace_dir` if given:
    `(its timing.json, wall s)`."""
    with tempfile.TemporaryDirectory(prefix="tcblran-bench-") as tmp:
        path = os.path.join(tmp, "config.json")
        with open(path, "w") as f:
            json.dump(OmegaConf.to_container(OmegaConf.structured(cfg)), f)
        run_dir = os.path.join(tmp, "run")
        command = [sys.executable, "-c", RUN_IN_SUBPROCESS, path, run_dir, *([trace_dir] if trace_dir else [])]
        _, total = timed(subprocess.run, command, cwd=REPO, check=True, capture_output=True)
        return json.loads(read_text(os.path.join(run_dir, run_lib.TIMING))), total


def real_run(setting: Setting, plan: Plan) -> dict:
    """`run_lib.train_and_evaluate` of the setting, cold, split by the trainer's own phase timings.

    The trainer's wall (`trainer_s`) splits into the train-step compile, the train time, the
    state init (its compile, mostly) and the rest (metrics, checkpoints, placement, logging);
    outside it come the data build, evaluation, peers and the result files.
    """
    cfg = with_train(setting.cfg, epochs=plan.real_epochs, steps=None) if plan.real_epochs else setting.cfg
    timing, total = timed_run(cfg)
    epochs = trainer_lib.num_epochs(cfg, timing["steps_per_epoch"])
    steps, wall, compile_s = epochs * timing["steps_per_epoch"], timing["trainer_s"], timing["compile_s"]
    counts = {"chunks": num_chunks(cfg.run, epochs), "checkpoints": timing["checkpoints"]}
    out = {
        "seeds": cfg.train.seeds, "epochs": epochs, "steps": steps, **counts, "devices": timing["devices"],
        "total_s": total, "wall_s": wall, "compile_s": compile_s, "train_s": timing["train_s"],
        "other_compile_s": timing["init_s"],
        "rest_s": max(wall - compile_s - timing["train_s"] - timing["init_s"], 0.0),
        "checkpoint_save_s": timing["checkpoint_s"] / counts["checkpoints"],
        "train_ms_per_step": 1e3 * timing["train_s"] / steps,
        "all_in_ms_per_step": 1e3 * (wall - compile_s) / steps,
        "loop_ms_per_step": 1e3 * (wall - compile_s - timing["init_s"]) / steps,
        **{k: timing[k] for k in ("data_s", "eval_s", "peers_s")},
        "results_s": max(total - wall - sum(timing[k] for k in ("data_s", "eval_s", "peers_s")), 0.0),
        "timing": timing,
    }
    return out | full_run_estimate(out, trainer_lib.num_epochs(setting.cfg, timing["steps_per_epoch"]))


def full_run_estimate(run: dict, full_epochs: int) -> dict:
    """The full-length run from a measured one: compiles, data and evaluation once, steps and the rest scaled."""
    scale = full_epochs / run["epochs"]
    once = sum(run[k] for k in ("compile_s", "other_compile_s", "data_s", "eval_s", "peers_s", "results_s"))
    full = once + (run["train_s"] + run["rest_s"]) * scale
    all_in = run["other_compile_s"] + (run["train_s"] + run["rest_s"]) * scale
    return {"full_epochs": full_epochs, "full_run_s": full, "full_run_extrapolated": scale != 1,
            "full_epoch_s": (full - run["data_s"]) / full_epochs,
            "full_all_in_ms_per_step": 1e3 * all_in / (run["steps"] * scale)}


def startup_probe(overrides) -> dict:
    """The default run (`python -m experiments.run`, the README's first command's job) in two fresh
    processes sharing an empty persistent compilation cache: cold, then warm. Wall seconds of each
    process and its `timing.json`."""
    out = {}
    with tempfile.TemporaryDirectory(prefix="tcblran-startup-") as tmp:
        env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=os.path.join(tmp, "cache"))
        for label in ("cold", "warm"):
            run_dir = os.path.join(tmp, label)
            command = [sys.executable, "-m", "experiments.run", f"hydra.run.dir={run_dir}", *overrides]
            _, wall = timed(subprocess.run, command, cwd=REPO, env=env, check=True, capture_output=True)
            out[label] = {"wall_s": wall, "timing": json.loads(read_text(os.path.join(run_dir, run_lib.TIMING)))}
    return out
