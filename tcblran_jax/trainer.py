"""The training loop: fresh or resumed state, compiled chunks of epochs, metrics lines, checkpoints.

The trainer times its own phases (`PhaseClock`); `timing.json` and the benchmark read them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from tcblran_jax import atomic
from tcblran_jax import checkpoint as ckpt_lib
from tcblran_jax import chunks as chunks_lib
from tcblran_jax import config as config_lib
from tcblran_jax import devices as devices_lib
from tcblran_jax import failures
from tcblran_jax import loggers as loggers_lib
from tcblran_jax import train as train_lib
from tcblran_jax import windows as windows_lib
from tcblran_jax.data import Dataset

log = logging.getLogger("tcblran_jax")

METRICS = "metrics.jsonl"
CHECKPOINTS = ckpt_lib.CHECKPOINTS


@dataclasses.dataclass
class PhaseClock:
    """Wall seconds per named phase, summed over every time the phase ran."""

    seconds: dict[str, float] = dataclasses.field(default_factory=dict)
    last: float = 0.0  # seconds of the phase that ended last

    @contextlib.contextmanager
    def phase(self, name: str):
        """Time the block as phase `name` (a `phase:NAME` span in a `jax.profiler` trace)."""
        t0 = time.perf_counter()
        try:
            with jax.profiler.TraceAnnotation(f"phase:{name}"):
                yield
        finally:
            self.last = time.perf_counter() - t0
            self.seconds[name] = self.seconds.get(name, 0.0) + self.last

    def trained(self) -> dict:
        """The compile and train seconds so far, as recorded with a checkpoint."""
        return {"compile_s": self.seconds.get("compile", 0.0), "train_s": self.seconds.get("train", 0.0)}

    def add_trained(self, meta: dict) -> None:
        """Count the compile and train seconds recorded with a checkpoint (a resume keeps them)."""
        for name in ("compile", "train"):
            self.seconds[name] = self.seconds.get(name, 0.0) + float(meta[f"{name}_s"])

    def timing(self) -> dict:
        """`{"<phase>_s": seconds}` for every phase."""
        return {f"{name}_s": s for name, s in self.seconds.items()}


@dataclasses.dataclass(frozen=True)
class Plan:
    """What one training run does: the step, its placement and its length."""

    step_cfg: train_lib.StepConfig
    mesh: jax.sharding.Mesh
    batching: str
    epochs: int
    fingerprint: str
    recorded_config: dict


def num_epochs(cfg: config_lib.Config, steps_per_epoch: int) -> int:
    """Training length in epochs: `train.epochs`, or `train.steps` optimiser steps rounded up to epochs."""
    if cfg.train.steps is None:
        return cfg.train.epochs
    return -(-cfg.train.steps // steps_per_epoch)


def plan(cfg: config_lib.Config, step_cfg: train_lib.StepConfig, fingerprint: str) -> Plan:
    max_devices = cfg.run.devices
    solves = step_cfg.spec.discretization == "expm" or step_cfg.spec.operator.solves
    if solves and jax.default_backend() == "cpu":
        max_devices = 1  # batched LAPACK calls (expm's solve) hung when two host devices ran them at once
    batching = cfg.run.batching or devices_lib.default_batching(step_cfg)
    return Plan(step_cfg=step_cfg, mesh=devices_lib.seed_mesh(cfg.train.seeds, max_devices), batching=str(batching),
                epochs=num_epochs(cfg, step_cfg.num_blocks), fingerprint=fingerprint,
                recorded_config=config_lib.recorded(cfg))


def fresh_state(cfg: config_lib.Config, step_cfg: train_lib.StepConfig, init: train_lib.Start = train_lib.Start(),
                stop: windows_lib.Windows | None = None) -> train_lib.TrainState:
    """The stacked initial states of `train.seeds` seeds, as host arrays (`train.init_seeds`);
    with early stopping's windows `stop`, each with its initial parameters as the best so far."""
    init_keys, shuffle_keys = train_lib.seed_keys(cfg.train.seed, cfg.train.seeds)
    state = train_lib.init_seeds(init_keys, shuffle_keys, cfg=step_cfg, start=init)
    if stop is None:
        return state
    return jax.tree.map(np.asarray, train_lib.start_best(state, stop, cfg=train_lib.compile_key(step_cfg)))


def restore_latest_readable(ckpts: ckpt_lib.Checkpoints, like: train_lib.TrainState, out_dir: str):
    """`(state, meta)` of the newest checkpoint that restores; a damaged one is set aside with a warning."""
    for epoch in sorted(ckpts.all_epochs(), reverse=True):
        try:
            state, meta = ckpts.restore(epoch, like.tree())
            if int(meta["epoch"]) != epoch:
                raise ValueError(f"its metadata says epoch {meta['epoch']}")
            return train_lib.TrainState(**state), meta
        except Exception as err:  # truncated or corrupted files
            moved = ckpts.set_aside(epoch)
            log.warning("checkpoint %d is unreadable (%s); moved to %s, trying an older one", epoch,
                        (str(err).splitlines() or [type(err).__name__])[0][:200], moved)
    raise config_lib.ConfigError(f"no readable checkpoint in {out_dir}/{CHECKPOINTS}; remove it to start afresh")


def check_resumable(cfg: config_lib.Config, out_dir: str, is_this_run) -> None:
    """Refuse, before anything is written, a folder whose checkpoints this run may not continue:
    any without `run.resume=true`, another config's with it (`is_this_run(meta)` false)."""
    ckpts = ckpt_lib.Checkpoints(os.path.join(out_dir, CHECKPOINTS), read_only=True)
    try:
        latest = ckpts.latest_epoch()
        if latest is None:
            return
        if not (cfg.run.resume or cfg.run.extend):
            raise config_lib.ConfigError(f"{out_dir} already holds checkpoints; pass run.resume=true to continue it, "
                                         "run.extend=true to train it longer, or run.overwrite=true to start afresh")
        try:
            meta = ckpts.meta(latest)
        except Exception:  # an unreadable newest checkpoint: `resume` sets it aside and checks an older one
            return
        if not is_this_run(meta):
            raise config_lib.ConfigError(f"run.resume=true but {out_dir} was trained with a different config"
                                         + ("" if cfg.run.extend else " (run.extend=true continues a shorter one)"))
    finally:
        ckpts.close()


def resume(plan: Plan, ckpts: ckpt_lib.Checkpoints, state, out_dir: str, is_this_run):
    """`(state, start_epoch, meta)`: the latest readable checkpoint when resuming (refused where
    `is_this_run(meta)` is false), else `state` at 0."""
    if ckpts.latest_epoch() is None:
        return state, 0, None
    host_state, meta = restore_latest_readable(ckpts, jax.tree.map(np.asarray, state), out_dir)
    if not is_this_run(meta):
        raise config_lib.ConfigError(f"run.resume=true but {out_dir} was trained with a different config")
    log.info("resumed from the checkpoint at epoch %d", int(meta["epoch"]))
    return jax.tree.map(jnp.asarray, host_state), int(meta["epoch"]), meta


def read_metrics(path: str, before_epoch: int) -> list[dict]:
    """The rows of an existing metrics file for epochs before `before_epoch`. A torn last line (a
    killed write) is dropped; any other line that is not a metrics row is dropped with a warning
    naming it (the file is rewritten from the rows kept)."""
    if not os.path.exists(path):
        return []
    rows = []
    with open(path) as f:
        lines = f.read().splitlines()
    for number, line in enumerate(lines, 1):
        try:
            row = json.loads(line)
            epoch = row["epoch"]
        except (json.JSONDecodeError, KeyError, TypeError):
            row, epoch = None, None
        if isinstance(row, dict) and isinstance(epoch, int) and not isinstance(epoch, bool):
            if epoch < before_epoch:
                rows.append(row)
        elif number < len(lines):
            log.warning("%s: line %d is not a metrics row (%.60s); it is dropped", path, number, line)
    return rows


def metric_rows(host: dict, first_epoch: int, step_cfg: train_lib.StepConfig) -> list[dict]:
    """One row per epoch of a chunk's `(S, E)` metrics (host arrays), with the epoch's learning rate."""
    rows = []
    for e in range(next(iter(host.values())).shape[1]):
        epoch = first_epoch + e
        row = {"epoch": epoch, "lr": step_cfg.learning_rate(epoch)}
        row.update({k: [None if not math.isfinite(x) else float(x) for x in v[:, e]] for k, v in host.items()})
        rows.append(row)
    return rows


def log_chunk(epoch: int, plan: Plan, host: dict, state, chunk_epochs: int, seconds: float) -> None:
    """The progress line (from the chunk's host metrics): epochs done, the loss over seeds, steps/s
    and the time left at that pace."""
    finite = lambda k: host[k][:, -1][np.isfinite(host[k][:, -1])]  # noqa: E731  (every seed may have diverged)
    over_seeds = lambda k, how: float(how(finite(k))) if finite(k).size else math.nan  # noqa: E731
    steps_per_s = chunk_epochs * plan.step_cfg.num_blocks / max(seconds, 1e-9)
    eta_s = (plan.epochs - epoch) * plan.step_cfg.num_blocks / steps_per_s
    log.info(
        "epoch %4d/%d  loss median %.4g [%.4g, %.4g]  id %.3g fwd %.3g tc %.3g  %.0f steps/s  ETA %.0f s  diverged %d",
        epoch, plan.epochs, over_seeds("loss", np.median), over_seeds("loss", np.min), over_seeds("loss", np.max),
        over_seeds("loss/id", np.median), over_seeds("loss/fwd", np.median), over_seeds("loss/tc", np.median),
        steps_per_s, eta_s, int(np.asarray(state.diverged).sum()),
    )


def checkpoint_due(epoch: int, total: int, run: config_lib.RunConfig, since_last_s: float) -> bool:
    """Whether to checkpoint after `epoch` of `total`: at the end; else every `run.checkpoint_every`
    epochs once `run.checkpoint_min_s` seconds have passed since the last checkpoint (or the start).
    On two cores the writer's 0.1 CPU-second per save slows training, and a short run loses little."""
    return epoch == total or (epoch % run.checkpoint_every == 0 and since_last_s >= run.checkpoint_min_s)


def train_chunks(cfg, plan: Plan, state, chunks, start: int, ckpts, metrics_path: str, clock: PhaseClock,
                 init: train_lib.Start = train_lib.Start()):
    """Epochs `start .. plan.epochs` in compiled chunks of `run.log_every` (`chunks`, a `chunk_runner`):
    `(final state, checkpoints written)`.

    A SIGINT or SIGTERM lets the chunk in flight finish; its state is checkpointed (and on disk)
    before `Stopped` is raised, so `run.resume=true` continues exactly there. After the last
    epoch, and before its checkpoint, the operator's `finalize` runs on the training data
    `init.data` (a least-squares refit).
    """
    rows = read_metrics(metrics_path, start)
    lines = [json.dumps(row) for row in rows]  # each row serialized once: the file is rewritten per chunk
    writers = loggers_lib.open_writers(cfg.run.loggers, os.path.dirname(metrics_path), rows,
                                       config=plan.recorded_config, wandb_mode=str(cfg.run.wandb_mode))
    epoch, saves, last_save, saved_at = start, 0, time.perf_counter(), start

    def save():
        with clock.phase("checkpoint"):
            meta = {"epoch": epoch, "fingerprint": plan.fingerprint, "config": plan.recorded_config}
            ckpts.save(epoch, state.tree(), meta | clock.trained(), params=train_lib.model_params(state))

    try:
        with failures.deferred_stops() as stops:
            while epoch < plan.epochs:
                n = min(cfg.run.log_every, plan.epochs - epoch)
                if not chunks.ready(n):
                    with clock.phase("compile"):
                        chunks.compile(state, jnp.int32(epoch), n)
                with clock.phase("train"):
                    state, metrics = jax.block_until_ready(chunks(state, jnp.int32(epoch), n))
                chunk_s = clock.last
                with clock.phase("metrics"):
                    host = {k: np.asarray(v) for k, v in metrics.items()}  # one transfer; no device op after it
                    new = metric_rows(host, epoch, plan.step_cfg)
                    lines += [json.dumps(row) for row in new]
                    atomic.write_atomic(metrics_path, "\n".join(lines) + "\n")
                    for writer in writers:
                        writer.write(new)
                epoch += n
                if epoch == plan.epochs and plan.step_cfg.spec.operator.refits:
                    refit = train_lib.finalize_seeds(train_lib.model_params(state), init.data, spec=plan.step_cfg.spec)
                    state = train_lib.with_model_params(state, refit)
                if checkpoint_due(epoch, plan.epochs, cfg.run, time.perf_counter() - last_save):
                    save()
                    saves, last_save, saved_at = saves + 1, time.perf_counter(), epoch
                log_chunk(epoch, plan, host, state, n, chunk_s)
                if stops.signum is not None:
                    if saved_at != epoch:
                        save()
                    ckpts.wait()
                    raise failures.Stopped(stops.signum, f"at epoch {epoch} of {plan.epochs} (checkpoint written); "
                                                         "resume with run.resume=true")
    finally:
        for writer in writers:
            writer.close()
    return state, saves


def train(cfg: config_lib.Config, dataset: Dataset, out_dir: str, ckpts: ckpt_lib.Checkpoints,
          step_cfg: train_lib.StepConfig, fingerprint: str, clock: PhaseClock,
          is_this_run, init: train_lib.Start = train_lib.Start(),
          before: chunks_lib.Ahead | None = None) -> tuple[train_lib.TrainState, dict]:
    """Train `train.seeds` models as one program into `out_dir`, checkpointing into `ckpts` and
    resuming from it (its checkpoints' meta accepted by `is_this_run`); `init` is what the pieces'
    initialisation reads (`run.fitted_model`); `before` a first chunk compiled before the data existed.

    Returns the stacked final state (host arrays) and how it ran (devices, steps per epoch, the
    epoch it resumed at); `clock` gets the phases' seconds. The last checkpoint may still be
    being written: `ckpts.close()` waits for it.
    """
    clock.seconds.setdefault("compile", 0.0)
    clock.seconds.setdefault("train", 0.0)
    with clock.phase("trainer"):
        run_plan = plan(cfg, step_cfg, fingerprint)
        chunks, stop, state_like = chunks_lib.runner_on(cfg, run_plan, dataset, init)
        first = min(cfg.run.log_every, run_plan.epochs - (ckpts.latest_epoch() or 0))  # a resume's guess
        log.info("training %d seeds on %d devices for %d epochs (steps per epoch: %d): initialising and compiling",
                 cfg.train.seeds, run_plan.mesh.size, run_plan.epochs, step_cfg.num_blocks)  # seconds before epoch 1
        with chunks_lib.compiled_ahead(chunks, state_like, first, before) as ahead:
            with clock.phase("init"):
                state = fresh_state(cfg, step_cfg, init, stop)
            with clock.phase("restore"):
                state, start, meta = resume(run_plan, ckpts, state, out_dir, is_this_run)
            if ahead is not None:  # a finished run resumed compiles nothing
                with clock.phase("compile"):  # what the compile takes beyond the init and restore
                    ahead.result()
        if meta is not None:  # the seconds that trained the checkpoint count too: a resume keeps them
            clock.add_trained(meta)
        state = devices_lib.shard_seeds(state, run_plan.mesh)
        state, saves = train_chunks(cfg, run_plan, state, chunks, start, ckpts, os.path.join(out_dir, METRICS),
                                    clock, init)
        host_state = jax.tree.map(np.asarray, state)
    info = {"devices": int(run_plan.mesh.size), "steps_per_epoch": step_cfg.num_blocks, "checkpoints": saves}
    return host_state, info | ({} if meta is None else {"resumed_at_epoch": start})
