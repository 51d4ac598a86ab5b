"""The compiled training chunk alone: S seeds as one program against a loop of S single-seed programs."""

from __future__ import annotations

import dataclasses
import math
import statistics
import time
from typing import Any

import jax
import jax.numpy as jnp

from tcblran_bench.instruments import cpu_meter, timed
from tcblran_bench.settings import Plan, Setting, with_train
from tcblran_jax import chunks as chunks_lib
from tcblran_jax import devices as devices_lib
from tcblran_jax import losses as losses_lib
from tcblran_jax import model as model_lib
from tcblran_jax import train as train_lib
from tcblran_jax import trainer as trainer_lib
from tcblran_jax import windows as windows_lib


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
    return Placed(state, chunks_lib.device_windows(setting.dataset, plan), plan.mesh, batching or plan.batching)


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
