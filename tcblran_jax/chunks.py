"""The compiled chunks of epochs: the training data placed on the devices, what runs the chunks
(resident data, or `streaming` parts), and their programs compiled ahead of the state's init and,
for a simulated run, before its data exist.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import logging
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from tcblran_jax import config as config_lib
from tcblran_jax import devices as devices_lib
from tcblran_jax import streaming
from tcblran_jax import train as train_lib
from tcblran_jax import windows as windows_lib
from tcblran_jax.data import Dataset

if TYPE_CHECKING:  # the trainer imports this module
    from tcblran_jax.trainer import Plan

log = logging.getLogger("tcblran_jax")


def device_windows(dataset: Dataset, plan: Plan) -> windows_lib.Series:
    """The scaled training trajectories and their windows' starts (`windows.Series`: each batch is
    gathered from them in the step), float32, replicated over the seed mesh straight from the host
    arrays (no default-device copy first)."""
    return devices_lib.replicate(windows_lib.dataset_series(dataset, plan.step_cfg.batch_size), plan.mesh)


def training_data(cfg: config_lib.Config, dataset: Dataset, plan: Plan):
    """The training trajectories for the chunks: on the device (`device_windows`), or in host parts
    streamed to it where they need more than `train.data_budget_mb` (`streaming.Parts`)."""
    parts = streaming.dataset_parts(dataset, plan.step_cfg.batch_size, cfg.train.data_budget_mb)
    if parts is None:
        return device_windows(dataset, plan)
    log.info("streaming the training data in %d parts of whole episodes (train.data_budget_mb=%g)",
             len(parts.series), cfg.train.data_budget_mb)
    return parts


class ResidentChunks:
    """Chunks of epochs on device-resident data (`device_windows`): one compiled `train.run_chunk`
    per chunk length `n` (at most two per run); `(state, first_epoch, n)` -> `(state, metrics (S, n))`."""

    def __init__(self, plan: Plan, data, hyper, stop=None):
        self.plan, self.data, self.hyper, self.stop, self.programs = plan, data, hyper, stop, {}

    def ready(self, num_epochs: int) -> bool:
        return num_epochs in self.programs

    def compile(self, state, first_epoch, num_epochs: int):
        """Compile (and keep) the chunk of `num_epochs` for `state`; returns the program."""
        self.programs[num_epochs] = train_lib.run_chunk.lower(
            state, self.data, first_epoch, self.hyper, self.stop, cfg=train_lib.compile_key(self.plan.step_cfg),
            num_epochs=num_epochs, mesh=self.plan.mesh, batching=self.plan.batching).compile()
        return self.programs[num_epochs]

    def __call__(self, state, first_epoch, num_epochs: int):
        return self.programs[num_epochs](state, self.data, first_epoch, self.hyper, self.stop)

    def signature(self, state, num_epochs: int) -> tuple:
        """What the compiled chunk of `num_epochs` for `state` depends on: the static step and every
        argument's tree, shapes, dtypes and shardings (the mesh), not their values."""
        args = (state, self.data, self.hyper, self.stop)
        leaves = tuple((a.shape, a.dtype, a.sharding) for a in jax.tree.leaves(args))
        static = (train_lib.compile_key(self.plan.step_cfg), self.plan.batching, num_epochs)
        return (*static, jax.tree.structure(args), leaves)


@dataclasses.dataclass(frozen=True)
class Ahead:
    """A fresh run's first chunk being compiled before the run's data exist (`compile_before_data`):
    what it is compiled for, and the program's future (the zeros it was compiled on are not kept)."""

    signature: tuple
    program: concurrent.futures.Future


def compile_before_data(cfg: config_lib.Config, shapes: Dataset, run_plan: Plan, start: train_lib.Start,
                        pool: concurrent.futures.Executor) -> Ahead | None:
    """Start compiling, in `pool`, the first chunk of a fresh run of `run_plan` on data shaped like
    `shapes` (zeros: `run.data_shapes`), `start` from them; None where the data would be streamed.
    `trainer.train` takes the program where its own first chunk has the same signature. The data are
    made meanwhile, Python work on one core of a cold run: the step's XLA compile takes the other."""
    if streaming.dataset_parts(shapes, run_plan.step_cfg.batch_size, cfg.train.data_budget_mb) is not None:
        return None
    chunks, _, state_like = runner_on(cfg, run_plan, shapes, start)
    first = min(cfg.run.log_every, run_plan.epochs)
    return Ahead(chunks.signature(state_like, first), pool.submit(chunks.compile, state_like, jnp.int32(0), first))


def runner_on(cfg: config_lib.Config, run_plan: Plan, dataset: Dataset, init: train_lib.Start):
    """`(runner, stop, state_like)`: what runs the chunks on `dataset`'s training data (`chunk_runner`),
    early stopping's held-out windows (None without it), and the abstract stacked state (from
    `init`) that the runner's programs compile for."""
    data, stop = training_data(cfg, dataset, run_plan), device_stop_windows(dataset, run_plan)
    state_like = devices_lib.seed_sharded(train_lib.abstract_seeds(run_plan.step_cfg, cfg.train.seeds, init, stop),
                                          run_plan.mesh)
    return chunk_runner(cfg, run_plan, data, stop), stop, state_like


def chunk_runner(cfg: config_lib.Config, plan: Plan, data, stop=None):
    """What runs the chunks of epochs: `ResidentChunks`, or `streaming.StreamedEpochs` for data in parts."""
    hyper = train_lib.hyperparameters(plan.step_cfg)
    if isinstance(data, streaming.Parts):
        return streaming.StreamedEpochs(data, cfg.train.seed, train_lib.compile_key(plan.step_cfg), plan.mesh,
                                        plan.batching, hyper, stop)
    return ResidentChunks(plan, data, hyper, stop)


@contextlib.contextmanager
def compiled_ahead(chunks, state_like, num_epochs: int, before: Ahead | None = None):
    """Compile the first chunk's program (`num_epochs` long) for the abstract state `state_like` in
    a background thread while the block runs; yields its future (None for 0 epochs). The block is the
    state init and restore. An XLA compile does not hold Python's lock (and already uses every
    core), so what this gains is the tracing and lowering of one beside the XLA compile of the
    other: 1.8-3.5 s of the 12.5-14.4 a cold default run spends there (docs/performance.md).
    `before`'s program, compiled while the data were made, serves where its signature is this chunk's."""
    with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="compile-ahead") as pool:
        if num_epochs <= 0:
            yield None
        elif before is not None and isinstance(chunks, ResidentChunks) \
                and before.signature == chunks.signature(state_like, num_epochs):
            yield pool.submit(_adopt, chunks, before, num_epochs)
        else:
            yield pool.submit(chunks.compile, state_like, jnp.int32(0), num_epochs)


def _adopt(chunks: ResidentChunks, before: Ahead, num_epochs: int) -> None:
    """`chunks` takes `before`'s program of `num_epochs` once it is compiled."""
    chunks.programs[num_epochs] = before.program.result()


def device_stop_windows(dataset: Dataset, plan: Plan) -> windows_lib.Windows | None:
    """Early stopping's held-out windows, float32, replicated over the seed mesh (None without it)."""
    if not plan.step_cfg.early_stopping:
        return None
    horizon = plan.step_cfg.weights.horizon
    return devices_lib.replicate(train_lib.windows_to_device(windows_lib.held_out_windows(dataset, horizon), horizon),
                                 plan.mesh)
