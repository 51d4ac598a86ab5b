"""Blocked cross-validation of the classical peers on their one training trajectory.

The trajectory is cut into contiguous blocks; each block in turn is held out, the candidates are
fitted on the transitions outside it and scored by short open-loop rollouts inside it. The
candidate with the lowest mean rollout MSE over the blocks wins (the first in grid order on ties).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, Hashable, Mapping, Sequence

import numpy as np

N_FOLDS = 4
CV_HORIZON = 15
DIVERGENCE_FACTOR = 1e6  # CV error above this times the data variance scores +inf


@dataclasses.dataclass(frozen=True)
class Fold:
    train_samples: np.ndarray  # sample indices outside the held-out block
    transitions: np.ndarray  # k with y[k], y[k+1] both outside the held-out block
    starts: np.ndarray  # held-out rollout starts
    horizon: int


def cross_validation_folds(T: int, n_folds: int = N_FOLDS, horizon: int = CV_HORIZON) -> list[Fold]:
    """Contiguous held-out blocks of a length-T trajectory.

    Training transitions are those with both ends outside the held-out block; the
    held-out block is scored by rollouts of ``min(horizon, len(block) // 2)`` steps
    from every start that keeps the rollout inside the block.
    """
    n_folds = min(n_folds, T // 4)
    if n_folds < 2:
        raise ValueError(
            f"y: cross-validation needs T >= 8 samples; got T={T} (pass rank/degree/ridge explicitly)"
        )
    edges = np.linspace(0, T, n_folds + 1).round().astype(int)
    k = np.arange(T - 1)
    folds = []
    for a, b in zip(edges[:-1], edges[1:]):
        h = int(min(horizon, max(1, (b - a) // 2)))
        folds.append(
            Fold(
                train_samples=np.concatenate([np.arange(a), np.arange(b, T)]),
                transitions=k[(k + 1 < a) | (k >= b)],
                starts=np.arange(a, b - h),
                horizon=h,
            )
        )
    return folds


def rollout_mse(predict: Callable, model, y: np.ndarray, u: np.ndarray, fold: Fold, limit: float) -> float:
    """MSE of the model's rollouts over the held-out block; +inf above `limit` or non-finite."""
    idx = fold.starts[:, None] + np.arange(fold.horizon)
    truth = y[np.concatenate([idx, idx[:, -1:] + 1], axis=1)]
    with np.errstate(all="ignore"):
        pred = predict(model, y[fold.starts], u[idx])
        mse = float(np.mean((pred - truth) ** 2))
    return mse if math.isfinite(mse) and mse <= limit else math.inf


def grid_search(y: np.ndarray, u: np.ndarray, keys: Sequence[Hashable],
                fit_fold: Callable[[Fold], Mapping[Hashable, object]], predict: Callable) -> tuple:
    """The best key and its mean fold score.

    `fit_fold(fold)` returns the fitted candidates of that fold by key; a key it leaves out (a
    candidate the fold cannot fit) scores +inf there.
    """
    limit = DIVERGENCE_FACTOR * (float(np.mean((y - y.mean(0)) ** 2)) + 1e-300)
    scores: dict = {key: [] for key in keys}
    for fold in cross_validation_folds(y.shape[0]):
        models = fit_fold(fold)
        for key in keys:
            scores[key].append(rollout_mse(predict, models[key], y, u, fold, limit) if key in models else math.inf)
    means = [float(np.mean(s)) for s in scores.values()]
    best = int(np.argmin(means))
    return list(scores)[best], means[best]
