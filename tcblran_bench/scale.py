"""Training at scale: peak memory and ms/step against the number of training samples (issue 31).

Each row is a fresh process (its peak RSS is its own) that builds episodes of 500 samples of the
pendulum setting's 64 channels and one input in memory, as `system=from_file` holds a file's
(float64, one array per episode; random walks, since only their size matters here), places them
as `trainer.train` does (`chunks.training_data`: resident, or streamed in parts over
`train.data_budget_mb`), and times the real chunk runner (`chunks.chunk_runner`) over the epoch's
first `steps` batches; a streamed row over its first three parts. The step's cost does not depend
on which batch it trains, so this is the full data's ms/step without a full epoch of 10^7 samples.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from tcblran_bench.instruments import in_fresh_process, status_mb
from tcblran_bench.settings import REPO, SETTINGS, compose, with_train
from tcblran_jax import chunks as chunks_lib
from tcblran_jax import data as data_lib
from tcblran_jax import devices as devices_lib
from tcblran_jax import run as run_lib
from tcblran_jax import streaming
from tcblran_jax import trainer as trainer_lib

EPISODE = 500  # samples per episode
STREAMED_PARTS = 3  # parts a streamed row trains on


def episodes_dataset(samples: int, channels: int, seed: int = 0) -> data_lib.Dataset:
    """`samples` samples in episodes of `EPISODE`, float64 like a read file, one episode at a time."""
    rng = np.random.default_rng(seed)
    episodes = [(np.cumsum(rng.normal(size=(EPISODE, channels)), axis=0) * 0.05, rng.uniform(-1, 1, (EPISODE - 1, 1)))
                for _ in range(max(1, samples // EPISODE))]
    y, u = episodes[0]
    scaler = data_lib.Scaler.fit(y)
    return data_lib.Dataset(y_train=y, u_train=u, scaler=scaler, state_basis=np.eye(channels), dt=0.1, eval_y=None,
                            eval_u=None, info={"system": "from_file"}, extra_train=tuple(episodes[1:]))


def scale_probe(samples: int, seeds: int, steps: int, budget_mb: float | None = None, overrides=()) -> dict:
    """One row: the data's size, where it lives, peak RSS and ms/step of `seeds` seeds (this process)."""
    cfg = with_train(compose([*SETTINGS["pendulum"], f"system.n_train={EPISODE}", *overrides]), seeds=seeds,
                     data_budget_mb=budget_mb)
    dataset = episodes_dataset(samples, cfg.system.lift_dim)
    rss_data = status_mb("VmRSS")
    step_cfg = run_lib.step_config(cfg, dataset)
    step_cfg = dataclasses.replace(step_cfg, num_blocks=min(step_cfg.num_blocks, steps))
    plan = trainer_lib.plan(cfg, step_cfg, fingerprint="")
    data = chunks_lib.training_data(cfg, dataset, plan)
    parts = len(data.series) if isinstance(data, streaming.Parts) else 0
    if parts:
        data = streaming.Parts(data.series[:STREAMED_PARTS], data.blocks[:STREAMED_PARTS])
    state = devices_lib.shard_seeds(trainer_lib.fresh_state(cfg, step_cfg), plan.mesh)
    runner = chunks_lib.chunk_runner(cfg, plan, data)
    t0 = time.perf_counter()
    runner.compile(state, jnp.int32(0), 1)
    compile_s = time.perf_counter() - t0
    state, _ = jax.block_until_ready(runner(state, jnp.int32(0), 1))  # warm: the first call's allocations
    t0 = time.perf_counter()
    state, _ = jax.block_until_ready(runner(state, jnp.int32(1), 1))
    seconds = time.perf_counter() - t0
    done = sum(data.blocks) if parts else step_cfg.num_blocks
    n, m = dataset.y_train.shape[1], dataset.u_train.shape[1]
    return {"samples": sum(y.shape[0] for y, _ in dataset.train_trajectories), "seeds": seeds, "channels": n + m,
            "data_mb": sum(y.nbytes + u.nbytes for y, u in dataset.train_trajectories) / 2**20,
            "series_mb": sum(streaming.episode_bytes(y.shape[0], n, m, cfg.train.batch_size)
                             for y, _ in dataset.train_trajectories) / 2**20,
            "budget_mb": budget_mb, "parts": parts, "devices": int(plan.mesh.size), "steps_timed": int(done),
            "ms_per_step": 1e3 * seconds / done, "compile_s": compile_s, "rss_after_data_mb": rss_data,
            "peak_rss_mb": status_mb("VmHWM")}


def scale_subprocess(samples: int, seeds: int, steps: int, budget_mb: float | None = None, overrides=()) -> dict:
    """`scale_probe` in a fresh process (its peak RSS its own); a failure is a row with its error."""
    result, proc = in_fresh_process("scale", "scale_probe", [samples, seeds, steps, budget_mb, list(overrides)], REPO)
    if result is not None:
        return result
    tail = (proc.stderr.strip().splitlines() or [f"exit {proc.returncode}"])[-1]
    return {"samples": samples, "seeds": seeds, "budget_mb": budget_mb, "error": tail[-300:]}


def measure_scale(plan, overrides=()) -> dict:
    """Every row of the plan: resident at each size and seed count, then streamed at the largest sizes."""
    rows = [scale_subprocess(n, s, plan.scale_steps, None, overrides) for n in plan.scale_samples for s in plan.scale_seeds]
    rows += [scale_subprocess(n, s, plan.scale_steps, plan.scale_budget_mb, overrides)
             for n in plan.scale_samples[-2:] for s in plan.scale_seeds]
    return {"rows": rows, **per_sample_bytes(rows)}


def per_sample_bytes(rows: list[dict]) -> dict:
    """The least-squares line of one seed's resident peak RSS against samples: `peak = base + slope x samples`."""
    ok = [r for r in rows if "error" not in r and not r["parts"] and r["seeds"] == min(x["seeds"] for x in rows)]
    if len(ok) < 2:
        return {}
    slope, base = np.polyfit([r["samples"] for r in ok], [r["peak_rss_mb"] * 2**20 for r in ok], 1)
    return {"bytes_per_sample": float(slope), "base_mb": float(base / 2**20), "channels": ok[0]["channels"]}
