"""Training windows: every start index of a trajectory with its next `horizon` observations and
inputs, cut into whole batches of consecutive start indices.

Training keeps the trajectories once (`Series`) and gathers each batch's windows by index inside
the compiled step, so its memory is the data, not every window's copy of it; `Windows` are the same
windows materialised (the held-out ones, tests, benchmarks).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tcblran_jax.data import Dataset


class Windows(NamedTuple):
    """For every start index i of the fit window: `y (N, K+1, n)`, `u (N, K, m)`, `mask (N, K+1)`.

    `y[i, k]` is the observation at time i + k, `u[i, k]` the input on [t_{i+k}, t_{i+k+1}), and
    `mask[i, k]` says whether time i + k lies inside the training data (zeros where it does not).
    """

    y: np.ndarray
    u: np.ndarray
    mask: np.ndarray


def training_windows(y: np.ndarray, u: np.ndarray, horizon: int) -> Windows:
    """Windows of `horizon` steps after every start index of `y (T, n)` under `u (T-1, m)`."""
    t, n = y.shape
    m = u.shape[1]
    y_pad = np.concatenate([y, np.zeros((horizon, n), y.dtype)])
    u_pad = np.concatenate([u, np.zeros((horizon + 1, m), u.dtype)])
    idx = np.arange(t)[:, None] + np.arange(horizon + 1)[None, :]
    return Windows(y=y_pad[idx], u=u_pad[idx[:, :horizon]], mask=idx < t)


class Series(NamedTuple):
    """The training trajectories one after another, and where their windows start.

    `y (T, n)` the scaled observations; `u (T, m)` the inputs, each trajectory's padded by one zero
    row so that `u[t]` acts between `y[t]` and `y[t+1]`; `starts (N,)` every window's first index, cut
    to whole batches per trajectory; `ends (N,)` the index just past its trajectory. Window `i` is
    `windows(self, i)`: exactly `training_windows` of its trajectory at that start.
    """

    y: jax.Array
    u: jax.Array
    starts: jax.Array
    ends: jax.Array

    def block(self, first, size: int, horizon: int) -> Windows:
        """The `size` windows from the `first`-th start (traced), gathered: `Windows` of `horizon` steps."""
        starts = jax.lax.dynamic_slice_in_dim(self.starts, first, size)
        ends = jax.lax.dynamic_slice_in_dim(self.ends, first, size)
        t = starts[:, None] + jnp.arange(horizon + 1)[None, :]  # (M, K+1)
        inside = t < ends[:, None]
        index = jnp.minimum(t, self.y.shape[0] - 1)  # past the data: masked, and zero as training_windows pads
        y = jnp.where(inside[..., None], self.y[index], jnp.zeros((), self.y.dtype))
        u = jnp.where(inside[:, :horizon, None], self.u[index[:, :horizon]], jnp.zeros((), self.u.dtype))
        return Windows(y, u, inside)


def dataset_series(dataset: Dataset, batch_size: int) -> Series:
    """The scaled training trajectories as one float32 `Series`, windows cut to whole batches (as
    `dataset_windows` cuts them), on the host."""
    return trajectories_series(dataset.train_trajectories, dataset.scaler, batch_size)


def trajectories_series(trajectories, scaler, batch_size: int) -> Series:
    """`(y, u)` trajectories scaled by `scaler`, one after another as a float32 host `Series`
    (filled in place, one trajectory at a time: no second copy of the data while it is built)."""
    lengths = [y.shape[0] for y, _ in trajectories]
    ys = np.empty((sum(lengths), trajectories[0][0].shape[1]), np.float32)
    us = np.zeros((sum(lengths), trajectories[0][1].shape[1]), np.float32)
    starts, ends, offset = [], [], 0
    for (y, u), t in zip(trajectories, lengths):
        ys[offset:offset + t] = scaler.scale(y)
        us[offset:offset + t - 1] = u
        keep = num_blocks(t, batch_size) * batch_size
        starts.append(offset + np.arange(keep))
        ends.append(np.full(keep, offset + t))
        offset += t
    return Series(ys, us, np.concatenate(starts).astype(np.int32), np.concatenate(ends).astype(np.int32))


def num_blocks(n_train: int, batch_size: int) -> int:
    """Batches per epoch: non-overlapping blocks of `batch_size` start indices (a partial tail is dropped)."""
    return n_train // batch_size


def dataset_windows(dataset: Dataset, horizon: int, batch_size: int) -> Windows:
    """The scaled training windows of every trajectory, each cut to whole batches and stacked, so
    that block b of an epoch is `batch_size` consecutive windows of one trajectory."""
    parts = []
    for y, u in dataset.train_trajectories:
        w = training_windows(dataset.scaler.scale(y), u, horizon)
        keep = num_blocks(y.shape[0], batch_size) * batch_size
        parts.append(Windows(w.y[:keep], w.u[:keep], w.mask[:keep]))
    return Windows(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("y", "u", "mask")))


def held_out_windows(dataset: Dataset, horizon: int) -> Windows:
    """The scaled windows of every start index of the held-out trajectories (`dataset.stop_train`)."""
    parts = [training_windows(dataset.scaler.scale(y), u, horizon) for y, u in dataset.stop_train]
    return Windows(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("y", "u", "mask")))


def block_starts(block: int, batch_size: int) -> np.ndarray:
    """Start indices of one contiguous batch."""
    return block * batch_size + np.arange(batch_size)
