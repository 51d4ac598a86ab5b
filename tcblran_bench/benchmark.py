"""Benchmarks of the training core and the paper grid: step times, compile, data, evaluation, memory.

`python -m experiments.benchmark [quick=true] [json=PATH]` runs `run` and `write`. Every number comes from the
real code paths: settings composed from `conf/` by Hydra, data from `run_lib.build_dataset`,
the compiled `train.run_chunk` placed and configured as `trainer.train` does (`trainer.plan`,
`trainer.device_windows`), and `run_lib.train_and_evaluate` itself, with the trainer's own phase
timings (`timing.json`), for the numbers "inside the real training loop".
"""

from __future__ import annotations

import contextlib
import dataclasses
import glob
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
from omegaconf import OmegaConf

from tcblran_bench.instruments import cpu_meter, machine_info, read_text, reset_peak_rss, rss_mb, status_mb, timed
from tcblran_bench.report import format_report
from tcblran_jax import config as config_lib
from tcblran_jax import data as data_lib
from tcblran_jax import devices as devices_lib
from tcblran_jax import evaluate as eval_lib
from tcblran_jax import losses as losses_lib
from tcblran_jax import model as model_lib
from tcblran_jax import run as run_lib
from tcblran_jax import train as train_lib
from tcblran_jax import trainer as trainer_lib
from tcblran_jax import windows as windows_lib
from tcblran_jax.config import ConfigError
from tcblran_studies.grid import NOISES, PAPER_MODELS, SYSTEMS

REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), os.pardir))
from experiments import CONF_DIR  # noqa: E402
SETTINGS = {  # the paper settings whose step time is measured
    "pendulum": ("system=pendulum", "noise=clean", "model=tcblran"),
    "vdp": ("system=vdp", "noise=clean", "model=tcblran"),
}
GRID = tuple((s, n, m) for s in SYSTEMS for n in NOISES for m in PAPER_MODELS)  # what reproduce runs
TARGETS = {  # issue 15's targets on a 2-core CPU, float32
    "startup_cold_s": 12.0,  # the default run (`python -m experiments.run`), wall, empty compilation cache
    "startup_warm_s": 7.0,  # ... with the persistent compilation cache warm
    "real_vs_chunk_pendulum": 1.1,  # the real loop's ms/step (compiles excluded) over the chunk's alone
    "real_vs_chunk_vdp": 1.1,
    "real_vs_torch": 0.5,  # 10 pendulum seeds: the real loop's ms/step over PyTorch's bmm step
    "grid_s": 480.0,  # the full paper grid, wall
    "memory_mb": 2048.0,  # peak host RSS of the 20-seed VdP program
}
PARTS = ("real", "grid", "memory", "startup")  # what skip=[...] may leave out


@dataclasses.dataclass(frozen=True)
class Plan:
    """How much to measure: seed counts, batchings, chunk length, how many timed steps and calls."""

    seeds: tuple[int, ...] = (1, 2, 5, 10, 20)
    batchings: tuple[str | None, ...] = (None,)  # None: the real loop's choice (run.batching or the default)
    chunk_epochs: int | None = None  # None: the config's run.log_every (the real loop's chunk)
    min_steps: int = 200
    min_calls: int = 5
    warmup_calls: int = 1
    real_epochs: int | None = None  # None: the config's training length
    memory_seeds: int = 20


QUICK = Plan(seeds=(1, 2, 10), chunk_epochs=10, min_steps=40, min_calls=3, real_epochs=100)


@dataclasses.dataclass(frozen=True)
class Setting:
    """One composed configuration with its dataset and step config."""

    name: str
    cfg: config_lib.Config
    dataset: data_lib.Dataset
    step_cfg: train_lib.StepConfig


# ---------------------------------------------------------------- settings


def compose(overrides, conf_dir: str = CONF_DIR) -> config_lib.Config:
    """A validated `Config` composed from `conf/` with Hydra overrides, as `experiments.run` sees it."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    config_lib.register()
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=conf_dir, version_base="1.3"):
            raw = hydra_compose(config_name="config", overrides=list(overrides))
    finally:
        GlobalHydra.instance().clear()
    return config_lib.validate(config_lib.to_config(raw))


def with_train(cfg: config_lib.Config, **changes) -> config_lib.Config:
    """`cfg` with the `train` fields of `changes` replaced."""
    return config_lib.validate(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **changes)))


def prepare(name: str, cfg: config_lib.Config) -> tuple[Setting, dict]:
    """The setting of `cfg`, and its dataset's build time on a cold (first) and a warm call."""
    jax.clear_caches()  # the first call pays the simulator's compile, as in a fresh process
    dataset, first = timed(run_lib.build_dataset, cfg)
    _, second = timed(run_lib.build_dataset, cfg)
    return Setting(name, cfg, dataset, run_lib.step_config(cfg, dataset)), {"first_s": first, "second_s": second}


# ---------------------------------------------------------------- the compiled chunk


def init_host(setting: Setting, num_seeds: int) -> train_lib.TrainState:
    """The stacked initial states of seeds `0 .. num_seeds-1` as host arrays (`trainer.fresh_state`)."""
    cfg = with_train(setting.cfg, seeds=num_seeds)
    return trainer_lib.fresh_state(cfg, setting.step_cfg)


def seed_slice(host_state: train_lib.TrainState, seeds: slice) -> train_lib.TrainState:
    """Some seeds of stacked host states (seed s has the same keys whatever the seed count)."""
    return jax.tree.map(lambda x: x[seeds], host_state)


def seed_count(state: train_lib.TrainState) -> int:
    """The length of the leading seed axis."""
    return int(state.diverged.shape[0])


@dataclasses.dataclass
class Placed:
    """Stacked states and training windows on a seed mesh, and how the seeds are batched there."""

    state: train_lib.TrainState
    windows: windows_lib.Windows
    mesh: Any
    batching: str

    @property
    def devices(self) -> int:
        """Devices on the seed mesh."""
        return int(self.mesh.size)


def place(setting: Setting, host_state: train_lib.TrainState, batching: str | None = None) -> Placed:
    """Stacked host states and the windows placed exactly as `trainer.train` places them (its
    `trainer.plan` for this seed count); `batching` overrides the plan's."""
    plan = trainer_lib.plan(with_train(setting.cfg, seeds=seed_count(host_state)), setting.step_cfg, fingerprint="")
    state = devices_lib.shard_seeds(jax.tree.map(jnp.asarray, host_state), plan.mesh)
    return Placed(state, trainer_lib.device_windows(setting.dataset, plan), plan.mesh, batching or plan.batching)


def compile_chunk(step_cfg: train_lib.StepConfig, placed: Placed, num_epochs: int):
    """The compiled chunk of `num_epochs` epochs as `trainer.train` compiles it, cold (the
    in-memory caches cleared; `experiments.benchmark` switches the persistent cache off), with its
    lowering and compile wall times; called as `chunk(state, windows, epoch)`."""
    jax.clear_caches()
    hyper = train_lib.hyperparameters(step_cfg)
    lowered, lower_s = timed(train_lib.run_chunk.lower, placed.state, placed.windows, jnp.int32(0), hyper,
                             cfg=train_lib.compile_key(step_cfg), num_epochs=num_epochs, mesh=placed.mesh,
                             batching=placed.batching)
    compiled, compile_s = timed(lowered.compile)
    def chunk(state, windows, epoch):
        return compiled(state, windows, epoch, hyper)

    chunk.compiled = compiled  # for its memory analysis
    return chunk, {"lower_s": lower_s, "xla_s": compile_s, "compile_s": lower_s + compile_s}


def call_chunk(compiled, state, windows, epoch: int):
    """One blocking call of a compiled chunk: `(new state, wall seconds)`."""
    t0 = time.perf_counter()
    out = compiled(state, windows, jnp.int32(epoch))
    jax.block_until_ready(out)
    return out[0], time.perf_counter() - t0


def chunk_epoch(i: int, num_epochs: int, total_epochs: int) -> int:
    """The first epoch of the i-th chunk, wrapped into the schedule of `total_epochs`."""
    return (i * num_epochs) % max(total_epochs, 1)


@dataclasses.dataclass
class Group:
    """Programs timed together: one compiled chunk called on each of `states` in turn (time summed)."""

    compiled: Any
    states: list
    windows: windows_lib.Windows


def time_rounds(groups: list[Group], calls: int, warmup: int, num_epochs: int, total_epochs: int) -> list[list[float]]:
    """Per group, the wall seconds of each round after warm-up.

    The groups alternate within a round, so a change of machine load hits them alike.
    """
    times = [[] for _ in groups]
    for i in range(warmup + calls):
        epoch = chunk_epoch(i, num_epochs, total_epochs)
        for g, group in enumerate(groups):
            total = 0.0
            for j, state in enumerate(group.states):
                group.states[j], t = call_chunk(group.compiled, state, group.windows, epoch)
                total += t
            if i >= warmup:
                times[g].append(total)
    return times


def _stats_ms(per_call_s: list[float], steps_per_call: int) -> dict:
    """Median, min and max milliseconds per step of calls of `steps_per_call` steps."""
    per_step = [1e3 * t / steps_per_call for t in per_call_s]
    return {
        "median_ms": statistics.median(per_step), "min_ms": min(per_step), "max_ms": max(per_step),
        "calls": len(per_step), "steps": len(per_step) * steps_per_call,
    }


def chunk_shape(setting: Setting, plan: Plan) -> tuple[int, int, int]:
    """`(epochs per call, steps per call, timed calls)` for the step-time measurement."""
    num_epochs = plan.chunk_epochs or setting.cfg.run.log_every
    steps_per_call = num_epochs * setting.step_cfg.num_blocks
    calls = max(plan.min_calls, math.ceil(plan.min_steps / steps_per_call))
    return num_epochs, steps_per_call, calls


def measure_seeds(setting: Setting, host_state: train_lib.TrainState, single, plan: Plan,
                  batching: str | None) -> dict:
    """Stacked seeds in one program against the same seeds as a loop of single-seed programs.

    `single` is the compiled one-seed chunk; the two are timed interleaved (`time_rounds`).
    """
    num_epochs, steps_per_call, calls = chunk_shape(setting, plan)
    count = seed_count(host_state)
    placed = place(setting, host_state, batching)
    compiled, compile_times = compile_chunk(setting.step_cfg, placed, num_epochs)
    singles = [place(setting, seed_slice(host_state, slice(s, s + 1))) for s in range(count)]
    groups = [Group(compiled, [placed.state], placed.windows),
              Group(single, [p.state for p in singles], singles[0].windows)]
    with cpu_meter() as cpu:
        vm, loop = time_rounds(groups, calls, plan.warmup_calls, num_epochs, setting.cfg.train.epochs)
    vm, loop = _stats_ms(vm, steps_per_call), _stats_ms(loop, steps_per_call)
    return {
        "seeds": count, "devices": placed.devices, "batching": placed.batching,
        "vmapped": vm | compile_times, "loop": loop, "ratio": vm["median_ms"] / loop["median_ms"],
        "per_seed_ms": vm["median_ms"] / count, "cpu": cpu,
    }


def step_gflop(setting: Setting) -> float:
    """GFLOP of one single-seed step's loss and gradient, from XLA's cost analysis (the short
    latent scan's body is counted once: an undercount of well under 1 %)."""
    cfg = setting.step_cfg
    params = model_lib.init_params(cfg.spec, jax.random.key(0))
    windows = windows_lib.dataset_windows(setting.dataset, cfg.weights.horizon, cfg.batch_size)
    batch = jax.tree.map(lambda v: v[: cfg.batch_size], train_lib.windows_to_device(windows, cfg.weights.horizon))
    grad = jax.jit(jax.value_and_grad(lambda p: losses_lib.total_loss(cfg.spec, p, batch, cfg.weights)[0]))
    cost = grad.lower(params).compile().cost_analysis()
    return float((cost[0] if isinstance(cost, list) else cost)["flops"]) / 1e9


def measure_steps(setting: Setting, plan: Plan) -> dict:
    """Stacked-seed and single-seed-loop step times for every seed count and batching of `plan`."""
    num_epochs, steps_per_call, _ = chunk_shape(setting, plan)
    host = init_host(setting, max(plan.seeds))
    single, single_compile = compile_chunk(setting.step_cfg, place(setting, seed_slice(host, slice(0, 1))), num_epochs)
    rows = [measure_seeds(setting, seed_slice(host, slice(0, s)), single, plan, b)
            for b in plan.batchings for s in plan.seeds]
    return {
        "epochs_per_call": num_epochs, "steps_per_call": steps_per_call, "steps_per_epoch": setting.step_cfg.num_blocks,
        "single_compile": single_compile, "rows": rows, "step_gflop": step_gflop(setting),
    }


# ---------------------------------------------------------------- the real training loop


def loop_counts(r: config_lib.RunConfig, epochs: int) -> dict:
    """How many chunks (compiled calls) and checkpoints `trainer.train` makes over `epochs` from 0."""
    ends = [min(e + r.log_every, epochs) for e in range(0, epochs, r.log_every)]
    return {"chunks": len(ends), "checkpoints": sum(e % r.checkpoint_every == 0 or e == epochs for e in ends)}


RUN_IN_SUBPROCESS = """
import experiments, json, sys
from tcblran_jax import config, run
run.train_and_evaluate(config.to_config(json.load(open(sys.argv[1]))), sys.argv[2])
"""


def timed_run(cfg: config_lib.Config) -> tuple[dict, float]:
    """`run_lib.train_and_evaluate` of `cfg` in a fresh process (as a user runs it; inside this
    one, after the step measurements, VdP trained 20 % slower), into a temporary folder, cold
    (this process's environment has the persistent cache off): `(its timing.json, wall s)`."""
    with tempfile.TemporaryDirectory(prefix="tcblran-bench-") as tmp:
        path = os.path.join(tmp, "config.json")
        with open(path, "w") as f:
            json.dump(OmegaConf.to_container(OmegaConf.structured(cfg)), f)
        run_dir = os.path.join(tmp, "run")
        _, total = timed(subprocess.run, [sys.executable, "-c", RUN_IN_SUBPROCESS, path, run_dir], cwd=REPO,
                         check=True, capture_output=True)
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
    counts = loop_counts(cfg.run, epochs)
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


# ---------------------------------------------------------------- the grid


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
        "steps": epochs * step_cfg.num_blocks, "chunks": loop_counts(cfg.run, epochs)["chunks"],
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


def torch_step(python: str, setting: Setting, seeds: int) -> dict:
    """`tcblran_bench/torch_step.py` (PyTorch, seeds batched with bmm) in the Python `python`, on
    the shapes and optimiser settings of `setting`: its JSON, with 1 and `seeds` seeds."""
    cfg, spec = setting.step_cfg, setting.step_cfg.spec
    flags = {"obs-dim": spec.obs_dim, "hidden": spec.hidden, "depth": spec.depth, "latent-dim": spec.latent_dim,
             "input-dim": spec.input_dim, "batch": cfg.batch_size, "horizon": cfg.weights.horizon, "lr": cfg.lr,
             "weight-decay": cfg.weight_decay, "grad-clip": cfg.grad_clip, "gamma-tc": cfg.weights.gamma_tc}
    script = os.path.join(os.path.dirname(__file__), "torch_step.py")
    return torch_reference(python, script, f"--seeds=1,{seeds}", *(f"--{k}={v}" for k, v in flags.items()))


def torch_reference(python: str, script: str, *args: str) -> dict:
    """A PyTorch script of the step run in the Python `python` with `args` (its JSON on stdout)."""
    return json.loads(subprocess.run([python, script, *args], check=True, capture_output=True, text=True).stdout)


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


# ---------------------------------------------------------------- memory (in a subprocess)


def memory_probe(name: str, num_seeds: int, num_epochs: int | None, overrides) -> dict:
    """Peak RSS of this process over compiling and running two chunks of `num_seeds` seeds.

    Reported for the whole process and from after the data build (the kernel's high-water mark reset).
    """
    setting, _ = prepare(name, compose([*SETTINGS[name], *overrides]))
    after_data, data_peak = status_mb("VmRSS"), rss_mb()
    reset = reset_peak_rss()
    num_epochs = num_epochs or setting.cfg.run.log_every
    placed = place(setting, init_host(setting, num_seeds))
    compiled, compile_times = compile_chunk(setting.step_cfg, placed, num_epochs)
    state = placed.state
    for i in range(2):
        state, _ = call_chunk(compiled, state, placed.windows, i * num_epochs)
    analysis = compiled.compiled.memory_analysis()
    sizes = {k: getattr(analysis, k) / 2**20 for k in ("argument_size_in_bytes", "output_size_in_bytes",
                                                        "temp_size_in_bytes", "generated_code_size_in_bytes")
             if analysis is not None and hasattr(analysis, k)}
    return {"setting": name, "seeds": num_seeds, "devices": placed.devices, "epochs_per_call": num_epochs,
            "batching": placed.batching, "rss_after_data_mb": after_data,
            "peak_rss_data_mb": data_peak, "peak_rss_program_mb": status_mb("VmHWM") if reset else None,
            "peak_rss_mb": rss_mb(), "xla_mb": sizes, **compile_times}


def memory_subprocess(name: str, num_seeds: int, num_epochs: int | None, overrides) -> dict:
    """`memory_probe` in a fresh process (the same XLA_FLAGS), so its peak RSS is its own."""
    code = ("import experiments, json, sys; from tcblran_bench import benchmark as b; "
            "print(json.dumps(b.memory_probe(*json.loads(sys.argv[1]))))")
    args = json.dumps([name, num_seeds, num_epochs, list(overrides)])
    proc = subprocess.run([sys.executable, "-c", code, args], cwd=REPO, capture_output=True, text=True)
    if proc.returncode:
        return {"setting": name, "seeds": num_seeds, "error": proc.stderr[-2000:]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------- targets


def default_rows(results: dict, name: str) -> list[dict]:
    """A setting's step-time rows under the real loop's batching (the first of the plan)."""
    rows = results["steps"][name]["rows"] if name in results["steps"] else []
    return [r for r in rows if r["batching"] == rows[0]["batching"]] if rows else []


def real_vs_chunk(results: dict, name: str) -> float | None:
    """The real loop's ms/step (compiles and state init excluded) over the compiled chunk's alone,
    for the real run's seed count and batching."""
    run = results["real"].get(name)
    row = next((r for r in default_rows(results, name) if run and r["seeds"] == run["seeds"]), None)
    return run["loop_ms_per_step"] / row["vmapped"]["median_ms"] if row else None


def real_vs_torch(results: dict) -> float | None:
    """The pendulum real loop's ms/step over the PyTorch step's for the same seed count."""
    run, torch = results["real"].get("pendulum"), results.get("torch")
    if not (run and torch):
        return None
    return run["loop_ms_per_step"] / torch["ms_per_step"][str(run["seeds"])]


def check_targets(results: dict) -> list[dict]:
    """Each target of the issue with its measured value and whether it is met (None: not measured)."""
    startup = results.get("startup", {})
    projected, measured = results.get("grid", {}), results.get("grid_measured", {})
    grid_measured = measured.get("wall_s") if measured.get("returncode") == 0 else None
    grid = grid_measured or (projected["total_s"] if projected.get("complete") else None)
    values = {
        "startup_cold_s": (startup.get("cold", {}).get("wall_s"), "wall of a fresh process"),
        "startup_warm_s": (startup.get("warm", {}).get("wall_s"), "wall of a fresh process"),
        "real_vs_chunk_pendulum": (real_vs_chunk(results, "pendulum"), "same run"),
        "real_vs_chunk_vdp": (real_vs_chunk(results, "vdp"), "same run"),
        "real_vs_torch": (real_vs_torch(results), "same run"),
        "grid_s": (grid, "measured" if grid_measured else "projected"),
        "memory_mb": (results.get("memory", {}).get("peak_rss_mb"), "whole process, data build included"),
    }
    return [{"target": k, "limit": TARGETS[k], "value": v, "met": None if v is None else bool(v <= TARGETS[k]),
             "note": note if v is not None else "not measured"} for k, (v, note) in values.items()]


# ---------------------------------------------------------------- entry point


@dataclasses.dataclass
class BenchmarkConfig:
    """The command line (`experiments/conf_tools/benchmark.yaml`); None: the plan's default."""

    quick: bool = False  # fewer seeds, steps and epochs: checks the harness
    settings: list[str] = dataclasses.field(default_factory=lambda: list(SETTINGS))
    seeds: Optional[list[int]] = None  # seed counts (default 1, 2, 5, 10, 20)
    batching: Optional[list[str]] = None  # vmap and/or map (default: the real loop's choice)
    chunk_epochs: Optional[int] = None  # epochs per timed call (default run.log_every)
    min_steps: Optional[int] = None  # timed steps per measurement at least (default 200)
    min_calls: Optional[int] = None  # timed calls per measurement at least (default 5)
    real_epochs: Optional[int] = None  # epochs of the real-loop run (default: the config's)
    json: Optional[str] = None  # also write every number to this path
    measure_grid: bool = False  # also run and time experiments.reproduce (long)
    skip: list[str] = dataclasses.field(default_factory=list)  # parts to leave out, of PARTS
    torch_python: Optional[str] = None  # a Python with torch (the [bench] extra): also time the PyTorch step
    torch_reference: Optional[str] = None  # with torch_python: also run this PyTorch reference script
    overrides: list[str] = dataclasses.field(default_factory=list)  # Hydra overrides of every setting
    debug: bool = False


def check(cfg) -> None:
    """Refuse a bad choice in one line."""
    for name, value, allowed in (("settings", cfg.settings, SETTINGS), ("batching", cfg.batching, ("vmap", "map")),
                                 ("skip", cfg.skip, PARTS)):
        if value is not None and (set(value) - set(allowed) or (name != "skip" and not value)):
            raise ConfigError(f"{name}={list(value)}: expected one or more of {list(allowed)}")
    if cfg.seeds is not None and not (cfg.seeds and min(cfg.seeds) >= 1):
        raise ConfigError(f"seeds={list(cfg.seeds)}: positive seed counts, e.g. [1,2,5,10,20]")
    for name in ("chunk_epochs", "min_steps", "min_calls", "real_epochs"):
        if cfg[name] is not None and cfg[name] < 1:
            raise ConfigError(f"{name}={cfg[name]} must be >= 1")


def make_plan(cfg) -> Plan:
    """The measurement plan of the command line."""
    plan = QUICK if cfg.quick else Plan()
    given = {
        "seeds": tuple(cfg.seeds) if cfg.seeds else None,
        "batchings": tuple(cfg.batching) if cfg.batching else None,
        **{k: cfg[k] for k in ("chunk_epochs", "min_steps", "min_calls", "real_epochs")},
    }
    return dataclasses.replace(plan, **{k: v for k, v in given.items() if v is not None})


@contextlib.contextmanager
def stage(results: dict, name: str, what: str):
    """Announce a part on stderr and record its wall and CPU seconds under `results["bench"][name]`."""
    print(f"[benchmark] {name}: {what}", file=sys.stderr, flush=True)
    with cpu_meter() as cpu:
        yield
    results["bench"][name] = cpu
    print(f"[benchmark] {name}: done in {cpu['wall_s']:.1f} s", file=sys.stderr, flush=True)


def run(cmd) -> dict:
    """Every measurement the command line (`BenchmarkConfig`) asks for, as one JSON-able dict."""
    check(cmd)
    plan, skip = make_plan(cmd), set(cmd.skip)
    results = {"machine": machine_info(), "quick": cmd.quick, "plan": dataclasses.asdict(plan),
               "overrides": list(cmd.overrides), "settings": {}, "data": {}, "steps": {}, "real": {}, "bench": {}}
    settings = {}
    for name in cmd.settings:
        cfg = compose([*SETTINGS[name], *cmd.overrides])
        with stage(results, f"{name}/data", "dataset simulation"):
            settings[name], results["data"][name] = prepare(name, cfg)
        results["settings"][name] = {"overrides": list(SETTINGS[name]), "seeds": cfg.train.seeds,
                                     "epochs": trainer_lib.num_epochs(cfg, settings[name].step_cfg.num_blocks),
                                     "shape": shape_key(settings[name].step_cfg)}
        with stage(results, f"{name}/steps", f"step times for S = {list(plan.seeds)}, one program vs a loop"):
            results["steps"][name] = measure_steps(settings[name], plan)
        if name == "pendulum" and cmd.torch_python:  # right after the JAX steps: the machine's speed drifts
            with stage(results, "torch", f"the PyTorch step in {cmd.torch_python}"):
                results["torch"] = torch_step(cmd.torch_python, settings[name], cfg.train.seeds)
                if cmd.torch_reference:
                    results["torch"]["reference"] = torch_reference(cmd.torch_python, cmd.torch_reference)
        if "real" not in skip:
            with stage(results, f"{name}/real", "run_lib.train_and_evaluate"):
                results["real"][name] = real_run(settings[name], plan)
    if "grid" not in skip:
        with stage(results, "grid", "data, evaluation and peers of every cell"):
            results["grid"] = project_grid(step_classes(settings, results["steps"], results["real"]), cmd.overrides)
    if cmd.measure_grid:
        with stage(results, "grid_measured", "python -m experiments.reproduce (long)"):
            results["grid_measured"] = measure_grid(cmd.overrides)
    if "memory" not in skip:
        with stage(results, "memory", f"vdp, {plan.memory_seeds} seeds, in a subprocess"):
            results["memory"] = memory_subprocess("vdp", plan.memory_seeds, plan.chunk_epochs, cmd.overrides)
    if "startup" not in skip:
        with stage(results, "startup", "the default run, cold and from the persistent cache, in subprocesses"):
            results["startup"] = startup_probe(cmd.overrides)
    results["machine"] |= {"load_avg_end": list(os.getloadavg()), "peak_rss_mb": rss_mb()}
    results["targets"] = check_targets(results)
    return results


def write(results: dict, path: str | None) -> None:
    """Print the table, and write every number to `path` if given."""
    print(format_report(results))
    if path:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "w") as f:
            json.dump(results, f, indent=1)
        print(f"wrote {path}")
