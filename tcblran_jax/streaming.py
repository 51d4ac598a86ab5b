"""Training data larger than a device's memory: whole episodes streamed from host memory in parts.

With `train.data_budget_mb` below what the training trajectories need on a device, the episodes
are grouped, in order, into parts of at most half the budget: two parts are on the device at once,
the one training and the next one arriving (its transfer is issued before the current part's
program is dispatched; JAX runs both asynchronously). Every part is padded to one shape, so one
compiled program trains on any of them, scanning its batches inside (the host loops over parts,
not steps), and a second one ends the epoch (its mean metrics, early stopping's check).

An epoch visits the parts in a random order (from `train.seed` and the epoch) and each part's
batches in a random order per seed (from the seed's shuffle key, the epoch and the part), so a
streamed run is a resident run with another shuffle: its numbers differ from the resident run's
as another batch order's do. Both orders depend only on the epoch, so it resumes exactly.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from tcblran_jax import config as config_lib
from tcblran_jax import devices as devices_lib
from tcblran_jax import train as train_lib
from tcblran_jax import windows as windows_lib
from tcblran_jax.windows import Series

MB = 2**20


class Parts(NamedTuple):
    """The training trajectories in parts: host `Series` padded to one shape, and each one's batches."""

    series: tuple[Series, ...]
    blocks: tuple[int, ...]


def episode_bytes(t: int, n: int, m: int, batch_size: int) -> int:
    """Device bytes of one episode of `t` samples in a `Series` (float32 data, int32 indices)."""
    return 4 * (t * (n + m) + 2 * windows_lib.num_blocks(t, batch_size) * batch_size)


def group_episodes(trajectories, batch_size: int, budget_mb: float | None) -> list[list[int]] | None:
    """The episodes of each part, in order, each part within half of `budget_mb`; None where the
    whole data fits the budget (or there is none). An episode over half the budget is refused."""
    sizes = [episode_bytes(y.shape[0], y.shape[1], u.shape[1], batch_size) for y, u in trajectories]
    if budget_mb is None or sum(sizes) <= budget_mb * MB:
        return None
    half = budget_mb * MB / 2
    if max(sizes) > half:
        raise config_lib.ConfigError(
            f"train.data_budget_mb={budget_mb}: an episode needs {max(sizes) / MB:.3g} MB on the device, over half "
            f"the budget (two parts are there at once); raise it to at least {2 * max(sizes) / MB:.3g} or cut the episodes")
    groups, size = [[]], 0
    for i, s in enumerate(sizes):
        if size + s > half:
            groups, size = groups + [[]], 0
        groups[-1].append(i)
        size += s
    return groups


def _padded(series: Series, rows: int, windows: int) -> Series:
    """`series` with zero rows and zero (never used) window entries appended up to the given sizes."""
    pad = lambda a, n: np.concatenate([a, np.zeros((n - a.shape[0],) + a.shape[1:], a.dtype)])  # noqa: E731
    return Series(pad(series.y, rows), pad(series.u, rows), pad(series.starts, windows), pad(series.ends, windows))


def dataset_parts(dataset, batch_size: int, budget_mb: float | None) -> Parts | None:
    """The training trajectories of `dataset` in parts (`group_episodes`), or None where they fit."""
    groups = group_episodes(dataset.train_trajectories, batch_size, budget_mb)
    if groups is None:
        return None
    trajectories = dataset.train_trajectories
    parts = [windows_lib.trajectories_series([trajectories[i] for i in g], dataset.scaler, batch_size) for g in groups]
    rows, windows = max(p.y.shape[0] for p in parts), max(p.starts.shape[0] for p in parts)
    return Parts(tuple(_padded(p, rows, windows) for p in parts), tuple(p.starts.shape[0] // batch_size for p in parts))


def part_order(root_seed: int, epoch: int, num_parts: int) -> np.ndarray:
    """The order an epoch visits the parts in (host side: the data is shared by every seed)."""
    return np.random.default_rng([root_seed, epoch]).permutation(num_parts)


def batch_order(shuffle_key, epoch, part_index, slots: int, num_blocks):
    """A seed's order of a part's `slots` batch slots in `epoch`: its `num_blocks` batches in a random
    order first, then the padding slots."""
    key = jax.random.fold_in(jax.random.fold_in(jax.random.wrap_key_data(shuffle_key), epoch), part_index)
    shuffled = jax.random.permutation(key, slots)
    return shuffled[jnp.argsort(shuffled >= num_blocks, stable=True)]


def _train_part(state, sums, part: Series, num_blocks, epoch, part_index, hyper, *, cfg: train_lib.StepConfig):
    """One seed's steps over the `num_blocks` batches of `part`, in its own random order: the state,
    and `sums` plus the steps' metrics."""
    cfg = train_lib.with_hyperparameters(cfg, hyper)
    m, horizon = cfg.batch_size, cfg.weights.horizon
    slots = part.starts.shape[0] // m
    order = batch_order(state.shuffle_key, epoch, part_index, slots, num_blocks)

    def body(carry, i):
        def step(carry):
            st, total = carry
            batch = train_lib.batch_of(part, order[i] * m, m, horizon)
            # a part's last step stores the operator's fit, so the epoch's last (that of its last part) does
            st, metrics = train_lib.train_step(st, batch, epoch, cfg=cfg, store=i == num_blocks - 1)
            return st, jax.tree.map(jnp.add, total, metrics)

        # `i` is the same for every seed, so under vmap this stays a branch: padding slots cost nothing
        return jax.lax.cond(i < num_blocks, step, lambda c: c, carry), None

    return jax.lax.scan(body, (state, sums), jnp.arange(slots))[0]


@functools.partial(jax.jit, static_argnames=("cfg", "mesh", "batching"), donate_argnums=(0, 1))
def train_part(state, sums, part, num_blocks, epoch, part_index, hyper, *, cfg, mesh: Mesh | None, batching: str):
    """`_train_part` for every seed: `(state, metric sums (S,))`."""
    fn = functools.partial(_train_part, cfg=cfg)
    return train_lib.seedwise(fn, (state, sums), (part, num_blocks, epoch, part_index, hyper), mesh=mesh,
                              batching=batching)


def metric_zeros(state, part: Series, cfg: train_lib.StepConfig) -> dict:
    """Host zeros `(S,)` for every metric a step reports (an epoch's sums start there)."""
    one = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape[1:], a.dtype), state)  # arrays or abstract values
    batch = train_lib.batch_of(part, 0, cfg.batch_size, cfg.weights.horizon)
    shapes = jax.eval_shape(functools.partial(train_lib.train_step, cfg=cfg), one, batch, jnp.int32(0))[1]
    num_seeds = jax.tree.leaves(state)[0].shape[0]
    return {k: np.zeros((num_seeds,) + v.shape, v.dtype) for k, v in shapes.items()}


def _end_epoch(state, sums, epoch, hyper, *held, cfg: train_lib.StepConfig):
    """One seed's epoch metrics (the mean of its steps'), after early stopping's check on `held`."""
    metrics = jax.tree.map(lambda s: s / cfg.num_blocks, sums)
    if held:
        state, metrics["loss/validation"] = train_lib.keep_best(state, train_lib.with_hyperparameters(cfg, hyper),
                                                                held[0], epoch + 1)
    return state, metrics


@functools.partial(jax.jit, static_argnames=("cfg", "mesh", "batching"), donate_argnums=(0, 1))
def end_epoch(state, sums, epoch, hyper, stop=None, *, cfg, mesh: Mesh | None, batching: str):
    """`_end_epoch` for every seed."""
    fn = functools.partial(_end_epoch, cfg=cfg)
    held = () if stop is None else (stop,)
    return train_lib.seedwise(fn, (state, sums), (epoch, hyper, *held), mesh=mesh, batching=batching)


class StreamedEpochs:
    """Chunks of epochs over `parts`, as `chunks.ResidentChunks` runs them on resident data:
    `compile(state, first_epoch, n)` builds the part's and the epoch end's programs (once, whatever
    `n`), and `(state, first_epoch, n)` -> `(state, metrics (S, n))`."""

    def __init__(self, parts: Parts, root_seed: int, cfg: train_lib.StepConfig, mesh: Mesh, batching: str, hyper,
                 stop=None):
        self.parts, self.root_seed, self.mesh, self.hyper, self.stop = parts, root_seed, mesh, hyper, stop
        self.static = {"cfg": cfg, "mesh": mesh, "batching": batching}
        self.programs, self.zeros = None, None

    def _on_device(self, index: int) -> Series:
        return devices_lib.replicate(self.parts.series[index], self.mesh)

    def ready(self, num_epochs: int) -> bool:
        return self.programs is not None

    def compile(self, state, first_epoch, num_epochs: int) -> None:
        i, part = jnp.int32(0), self._on_device(0)
        self.zeros = metric_zeros(state, part, self.static["cfg"])
        sums = devices_lib.shard_seeds(self.zeros, self.mesh)
        self.programs = (train_part.lower(state, sums, part, i, i, i, self.hyper, **self.static).compile(),
                         end_epoch.lower(state, sums, i, self.hyper, self.stop, **self.static).compile())

    def __call__(self, state, first_epoch, num_epochs: int):
        train, end = self.programs
        rows = []
        for epoch in range(int(first_epoch), int(first_epoch) + num_epochs):
            order = part_order(self.root_seed, epoch, len(self.parts.series))
            arriving, sums = self._on_device(order[0]), devices_lib.shard_seeds(self.zeros, self.mesh)
            for k, index in enumerate(order):
                current = arriving
                if k + 1 < len(order):
                    arriving = self._on_device(order[k + 1])  # double buffering: sent while `current` trains
                state, sums = train(state, sums, current, jnp.int32(self.parts.blocks[index]), jnp.int32(epoch),
                                    jnp.int32(index), self.hyper)
            state, metrics = end(state, sums, jnp.int32(epoch), self.hyper, self.stop)
            rows.append(metrics)
        return state, jax.tree.map(lambda *per_epoch: jnp.stack(per_epoch, axis=1), *rows)
