"""Training windows: every start index of a trajectory with its next `horizon` observations and
inputs, cut into whole batches of consecutive start indices."""

from __future__ import annotations

from typing import NamedTuple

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
