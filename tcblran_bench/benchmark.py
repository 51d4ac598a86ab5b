"""The benchmark's command: which parts to measure, and every measurement in one JSON-able dict.

`python -m experiments.benchmark [quick=true] [json=PATH]` runs `run` and `write`. The parts live
beside it: `chunk` (step times), `real_loop` (the real run and the default run's start-up),
`grid`, `memory`, `scale` (memory and step time against the data's size), `pytorch`, `loop_profile` (a `jax.profiler` trace of the real loop) and `targets` (issue
15's). Every number comes from the real code paths: settings composed from `conf/` by Hydra, data from `run_lib.build_dataset`,
the compiled `train.run_chunk` placed and configured as `trainer.train` does (`trainer.plan`,
`chunks.device_windows`), and `run_lib.train_and_evaluate` itself, with the trainer's own phase
timings (`timing.json`), for the numbers "inside the real training loop".
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import sys
from typing import Optional

from tcblran_bench.chunk import measure_steps
from tcblran_bench.grid import measure_grid, project_grid, shape_key, step_classes
from tcblran_bench.instruments import cpu_meter, machine_info, rss_mb
from tcblran_bench.memory import memory_subprocess
from tcblran_bench.loop_profile import profile_config, profiled_run
from tcblran_bench.pytorch import torch_reference, torch_step
from tcblran_bench.real_loop import real_run, startup_probe
from tcblran_bench.scale import measure_scale
from tcblran_bench.report import format_report
from tcblran_bench.settings import QUICK, SETTINGS, Plan, compose, prepare
from tcblran_bench.targets import check_targets
from tcblran_jax import trainer as trainer_lib
from tcblran_jax.cli import ToolRun, check_choices, check_counts
from tcblran_jax.config import ConfigError

PARTS = ("steps", "real", "profile", "grid", "memory", "startup", "scale")  # what skip=[...] may leave out


@dataclasses.dataclass
class BenchmarkConfig:
    """The command line (`conf/tools/benchmark.yaml`); None: the plan's default."""

    quick: bool = False  # fewer seeds, steps and epochs: checks the harness
    settings: list[str] = dataclasses.field(default_factory=lambda: list(SETTINGS))
    seeds: Optional[list[int]] = None  # seed counts (default 1, 2, 5, 10, 20)
    batching: Optional[list[str]] = None  # vmap and/or map (default: the real loop's choice)
    chunk_epochs: Optional[int] = None  # epochs per timed call (default run.log_every)
    min_steps: Optional[int] = None  # timed steps per measurement at least (default 200)
    min_calls: Optional[int] = None  # timed calls per measurement at least (default 5)
    real_epochs: Optional[int] = None  # epochs of the real-loop run (default: the config's)
    scale_samples: Optional[list[int]] = None  # training samples of the scale table's rows (default 1e4 .. 1e7)
    scale_seeds: Optional[list[int]] = None  # seed counts of the scale table (default 1, 10)
    json: Optional[str] = None  # also write every number to this path
    measure_grid: bool = False  # also run and time experiments.reproduce (long)
    skip: list[str] = dataclasses.field(default_factory=list)  # parts to leave out, of PARTS
    torch_python: Optional[str] = None  # a Python with torch (the [bench] extra): also time the PyTorch step
    torch_reference: Optional[str] = None  # with torch_python: also run this PyTorch reference script
    overrides: list[str] = dataclasses.field(default_factory=list)  # Hydra overrides of every setting
    run: ToolRun = dataclasses.field(default_factory=ToolRun)  # run.debug=true: tracebacks


def check(cfg) -> None:
    """Refuse a bad choice in one line."""
    check_choices(cfg, {"settings": SETTINGS, "batching": ("vmap", "map"), "skip": PARTS}, may_be_empty=("skip",))
    for name, what, example in (("seeds", "seed counts", "[1,2,5,10,20]"), ("scale_samples", "counts", "[10000,1000000]"),
                                ("scale_seeds", "counts", "[1,10]")):
        if cfg[name] is not None and not (cfg[name] and min(cfg[name]) >= 1):
            raise ConfigError(f"{name}={list(cfg[name])}: positive {what}, e.g. {example}")
    check_counts(cfg, ("chunk_epochs", "min_steps", "min_calls", "real_epochs"))


def make_plan(cfg) -> Plan:
    """The measurement plan of the command line."""
    plan = QUICK if cfg.quick else Plan()
    given = {
        "seeds": tuple(cfg.seeds) if cfg.seeds else None,
        "batchings": tuple(cfg.batching) if cfg.batching else None,
        "scale_samples": tuple(cfg.scale_samples) if cfg.scale_samples else None,
        "scale_seeds": tuple(cfg.scale_seeds) if cfg.scale_seeds else None,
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
               "overrides": list(cmd.overrides), "settings": {}, "data": {}, "steps": {}, "real": {}, "profile": {}, "bench": {}}
    settings = {}
    for name in cmd.settings:
        cfg = compose([*SETTINGS[name], *cmd.overrides])
        with stage(results, f"{name}/data", "dataset simulation"):
            settings[name], results["data"][name] = prepare(name, cfg)
        results["settings"][name] = {"overrides": list(SETTINGS[name]), "seeds": cfg.train.seeds,
                                     "epochs": trainer_lib.num_epochs(cfg, settings[name].step_cfg.num_blocks),
                                     "shape": shape_key(settings[name].step_cfg)}
        if "steps" not in skip:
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
        if "profile" not in skip:
            with stage(results, f"{name}/profile", f"the real loop under jax.profiler, {plan.profile_epochs} epochs"):
                results["profile"][name] = profiled_run(profile_config(settings[name].cfg, plan.profile_epochs))
    if not {"grid", "steps"} & skip:  # the projection reads the step times
        with stage(results, "grid", "data, evaluation and peers of every cell"):
            results["grid"] = project_grid(step_classes(settings, results["steps"], results["real"]), cmd.overrides)
    if cmd.measure_grid:
        with stage(results, "grid_measured", "python -m experiments.reproduce (long)"):
            results["grid_measured"] = measure_grid(cmd.overrides)
    if "memory" not in skip:
        with stage(results, "memory", f"vdp, {plan.memory_seeds} seeds, in a subprocess"):
            results["memory"] = memory_subprocess("vdp", plan.memory_seeds, plan.chunk_epochs, cmd.overrides)
    if "scale" not in skip:
        with stage(results, "scale", f"{list(plan.scale_samples)} samples x {list(plan.scale_seeds)} seeds, a "
                                     "subprocess each"):
            results["scale"] = measure_scale(plan, cmd.overrides)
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
