"""Fitting the classical peers: DMDc, EDMDc, bilinear EDMD and persistence (numpy only).

Every fit function takes one training trajectory ``y`` of shape (T, n) and inputs
``u`` of shape (T - 1, m), ``u[k]`` being held between ``y[k]`` and ``y[k + 1]`` (and
optionally ``extra`` further trajectories), and returns a model of ``peers.models``.

Hyper-parameters passed as ``None`` are chosen by blocked cross-validation on the
training trajectories only (``peers.cv``); the chosen values and
the cross-validated score are recorded on the fitted model.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable, Mapping, Sequence

import numpy as np

from tcblran_jax.peers import cv
from tcblran_jax.peers.cv import cross_validation_folds
from tcblran_jax.peers.models import (BilinearEDMDModel, DMDcModel, EDMDcModel, Model, PersistenceModel, check_finite,
                                      readonly, monomial_dictionary, n_dictionary_terms, predict)


RANK_GRID: tuple[int, ...] = (2, 3, 4, 6, 8)
DEGREE_GRID: tuple[int, ...] = (1, 2, 3)
RIDGE_GRID: tuple[float, ...] = (1e-8, 1e-6, 1e-4, 1e-2)


# --------------------------------------------------------------------------- validation


def _as_training(y, u) -> tuple[np.ndarray, np.ndarray]:
    """Validate a training pair: y (T, n) with T >= 2, u (T - 1, m) with m >= 1."""
    y = np.asarray(y, dtype=float)
    u = np.asarray(u, dtype=float)
    if y.ndim != 2 or y.shape[0] < 2 or y.shape[1] < 1:
        raise ValueError(f"y must have shape (T, n) with T >= 2, n >= 1; got {y.shape}")
    if u.ndim != 2 or u.shape[1] < 1:
        raise ValueError(f"u must have shape (T - 1, m) with m >= 1; got {u.shape}")
    if u.shape[0] != y.shape[0] - 1:
        raise ValueError(
            f"len(u) must equal len(y) - 1 = {y.shape[0] - 1}; got u.shape={u.shape}"
        )
    check_finite("y", y)
    check_finite("u", u)
    return y, u


def _transitions(y, u, extra) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`(yk, uk, yk1, samples)`: the one-step transitions of `(y, u)` and of every `extra`
    trajectory (none across two of them), and all their samples."""
    pairs = [(y, u), *(_as_training(*pair) for pair in extra)]
    if any(a.shape[1] != y.shape[1] or b.shape[1] != u.shape[1] for a, b in pairs):
        raise ValueError("extra trajectories must have the channels and inputs of y and u")
    return (np.concatenate([a[:-1] for a, _ in pairs]), np.concatenate([b for _, b in pairs]),
            np.concatenate([a[1:] for a, _ in pairs]), np.concatenate([a for a, _ in pairs]))


def _check_rank(rank, max_rank: int) -> int:
    if isinstance(rank, bool) or not isinstance(rank, (int, np.integer)):
        raise ValueError(f"rank must be an int or None; got {rank!r}")
    if not 1 <= rank <= max_rank:
        raise ValueError(f"rank must lie in [1, {max_rank}] (min(T, n)); got {rank}")
    return int(rank)


def _check_degree(degree) -> int:
    if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)) or degree < 1:
        raise ValueError(f"degree must be an int >= 1 or None; got {degree!r}")
    return int(degree)


def _check_ridge(ridge) -> float:
    try:
        value = float(ridge)
    except (TypeError, ValueError):
        raise ValueError(f"ridge must be a float >= 0 or None; got {ridge!r}") from None
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"ridge must be a finite float >= 0 or None; got {ridge!r}")
    return value


# --------------------------------------------------------------------------- numerics


def _pca(y_TxN: np.ndarray, centered: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Mean (n,), left singular vectors of the snapshots (n, min(T, n)), RMS scale."""
    mean = y_TxN.mean(axis=0) if centered else np.zeros(y_TxN.shape[1])
    _, s, vt = np.linalg.svd(y_TxN - mean, full_matrices=False)
    scale = float(s[0] / math.sqrt(y_TxN.shape[0])) if s.size and s[0] > 0 else 1.0
    return mean, vt.T, scale


def _svd(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    u, s, vt = np.linalg.svd(x, full_matrices=False)
    tol = (s[0] if s.size else 0.0) * max(x.shape) * np.finfo(float).eps
    return u, s, vt, tol


def _ridge_solve(factors, target: np.ndarray, ridge: float) -> np.ndarray:
    """W minimising |X W - target|^2 + ridge * s_max(X)^2 |W|^2 (min-norm if ridge == 0)."""
    u, s, vt, tol = factors
    if s.size == 0 or s[0] == 0:
        return np.zeros((vt.shape[1], target.shape[1]))
    if ridge > 0:
        f = s / (s**2 + ridge * s[0] ** 2)
    else:
        f = np.divide(1.0, s, out=np.zeros_like(s), where=s > tol)
    return vt.T @ (f[:, None] * (u.T @ target))



# --------------------------------------------------------------------------- fit cores


def _dmdc_models(basis, yk, uk, yk1, ridges: Sequence[float], rank: int) -> list[DMDcModel]:
    """Fit reduced A, B on transitions (yk, uk) -> yk1 for every ridge."""
    z, z1 = yk @ basis, yk1 @ basis
    factors = _svd(np.concatenate([z, uk], axis=1))
    models = []
    for ridge in ridges:
        w = _ridge_solve(factors, z1, ridge)
        models.append(
            DMDcModel(basis=readonly(basis), A=readonly(w[:rank].T), B=readonly(w[rank:].T),
                      rank=rank, ridge=float(ridge))
        )
    return models


def _edmd_models(mean, basis, scale, yk, uk, yk1, *, rank, degree, ridges, bilinear, relift):
    """Fit the lifted (bilinear) dynamics on transitions for every ridge."""
    psi = monomial_dictionary((yk - mean) @ basis / scale, degree)
    target = monomial_dictionary((yk1 - mean) @ basis / scale, degree)[:, 1:]
    p, m = psi.shape[1], uk.shape[1]
    if bilinear:
        uu = np.concatenate([np.ones((uk.shape[0], 1)), uk], axis=1)
        x = (uu[:, :, None] * psi[:, None, :]).reshape(psi.shape[0], -1)
    else:
        x = np.concatenate([psi, uk], axis=1)
    factors = _svd(x)
    models = []
    for ridge in ridges:
        w = _ridge_solve(factors, target, ridge)
        a = np.zeros((p, p))
        a[0, 0] = 1.0
        a[1:] = w[:p].T
        common = dict(mean=readonly(mean), basis=readonly(basis), scale=float(scale),
                      rank=rank, degree=degree, ridge=float(ridge), relift=bool(relift))
        if bilinear:
            b = np.zeros((m, p, p))
            for i in range(m):
                b[i, 1:] = w[p * (i + 1) : p * (i + 2)].T
            models.append(BilinearEDMDModel(A=readonly(a), B=readonly(b), **common))
        else:
            b = np.zeros((p, m))
            b[1:] = w[p:].T
            models.append(EDMDcModel(A=readonly(a), B=readonly(b), **common))
    return models


def _n_regressors(rank: int, degree: int, m: int, bilinear: bool) -> int:
    p = n_dictionary_terms(rank, degree)
    return p * (m + 1) if bilinear else p + m


# --------------------------------------------------------------------------- CV


def _rank_grid(y: np.ndarray, folds: list[cv.Fold], rank) -> list[int]:
    if rank is not None:
        return [_check_rank(rank, min(y.shape))]
    cap = min(y.shape[1], y.shape[0] - 1, min(len(f.train_samples) for f in folds) - 1)
    cap = max(cap, 1)
    return [r for r in RANK_GRID if r <= cap] or [cap]


def _cv_dmdc(y, u, ranks, ridges):
    def fit_fold(fold):
        _, v, _ = _pca(y[fold.train_samples], centered=False)
        t = fold.transitions
        return {(r, rd): model for r in ranks if r <= v.shape[1]
                for rd, model in zip(ridges, _dmdc_models(v[:, :r], y[t], u[t], y[t + 1], ridges, r))}

    return cv.grid_search(y, u, [(r, rd) for r in ranks for rd in ridges], fit_fold, predict)


def _cv_edmd(y, u, ranks, degrees, ridges, *, bilinear, relift):
    m = u.shape[1]
    n_train = min(len(f.transitions) for f in cross_validation_folds(y.shape[0]))
    configs = [(r, d) for r in ranks for d in degrees
               if _n_regressors(r, d, m, bilinear) <= n_train]
    if not configs:
        configs = [(min(ranks), min(degrees))]

    def fit_fold(fold):
        mean, v, scale = _pca(y[fold.train_samples], centered=True)
        t = fold.transitions
        return {(r, d, rd): model for r, d in configs if r <= v.shape[1]
                for rd, model in zip(ridges, _edmd_models(mean, v[:, :r], scale, y[t], u[t], y[t + 1], rank=r,
                                                          degree=d, ridges=ridges, bilinear=bilinear, relift=relift))}

    return cv.grid_search(y, u, [(r, d, rd) for r, d in configs for rd in ridges], fit_fold, predict)


# --------------------------------------------------------------------------- public fits


def fit_dmdc(y_TxN, u_Tm1xM, *, rank: int | None = None, ridge: float | None = 0.0, extra=()) -> DMDcModel:
    """Fit DMDc ``z+ = A z + B u`` in the top-``rank`` POD basis of y (uncentered).

    Args:
      y_TxN: training observations (T, n).
      u_Tm1xM: inputs (T - 1, m).
      rank: POD rank in [1, min(T, n)]; None -> blocked CV over RANK_GRID.
      ridge: ridge relative to the largest squared singular value of the
        regressor; 0 -> minimum-norm least squares; None -> CV over RIDGE_GRID.
      extra: more training trajectories ``((y, u), ...)``: the cross-validation runs on
        ``(y_TxN, u_Tm1xM)``, the final fit on the transitions of all of them.
    """
    y, u = _as_training(y_TxN, u_Tm1xM)
    cv_mse = math.nan
    if rank is not None:
        rank = _check_rank(rank, min(y.shape))
    if ridge is not None:
        ridge = _check_ridge(ridge)
    if rank is None or ridge is None:
        ranks = _rank_grid(y, cross_validation_folds(y.shape[0]), rank)
        ridges = list(RIDGE_GRID) if ridge is None else [ridge]
        (rank, ridge), cv_mse = _cv_dmdc(y, u, ranks, ridges)
    yk, uk, yk1, samples = _transitions(y, u, extra)
    _, v, _ = _pca(samples, centered=False)
    (model,) = _dmdc_models(v[:, :rank], yk, uk, yk1, [ridge], rank)
    return dataclasses.replace(model, cv_mse=cv_mse)


def _fit_edmd(y_TxN, u_Tm1xM, rank, degree, ridge, relift, bilinear, extra):
    y, u = _as_training(y_TxN, u_Tm1xM)
    cv_mse = math.nan
    if rank is not None:
        rank = _check_rank(rank, min(y.shape))
    if degree is not None:
        degree = _check_degree(degree)
    if ridge is not None:
        ridge = _check_ridge(ridge)
    if rank is None or degree is None or ridge is None:
        ranks = _rank_grid(y, cross_validation_folds(y.shape[0]), rank)
        degrees = list(DEGREE_GRID) if degree is None else [degree]
        ridges = list(RIDGE_GRID) if ridge is None else [ridge]
        (rank, degree, ridge), cv_mse = _cv_edmd(
            y, u, ranks, degrees, ridges, bilinear=bilinear, relift=relift
        )
    yk, uk, yk1, samples = _transitions(y, u, extra)
    mean, v, scale = _pca(samples, centered=True)
    (model,) = _edmd_models(mean, v[:, :rank], scale, yk, uk, yk1, rank=rank,
                            degree=degree, ridges=[ridge], bilinear=bilinear, relift=relift)
    return dataclasses.replace(model, cv_mse=cv_mse)


def fit_edmdc(y_TxN, u_Tm1xM, *, rank: int | None = None, degree: int | None = None,
              ridge: float | None = None, relift: bool = False, extra=()) -> EDMDcModel:
    """Fit EDMDc ``psi+ = A psi + B u`` on monomials of the centered PCA coordinates.

    Args:
      y_TxN: training observations (T, n).
      u_Tm1xM: inputs (T - 1, m).
      rank: PCA rank in [1, min(T, n)]; None -> CV over RANK_GRID.
      degree: maximal monomial degree >= 1; None -> CV over DEGREE_GRID.
      ridge: relative ridge >= 0 (see fit_dmdc); None -> CV over RIDGE_GRID.
      relift: re-lift the predicted reduced state through the dictionary each step.
      extra: more training trajectories (see fit_dmdc).
    """
    return _fit_edmd(y_TxN, u_Tm1xM, rank, degree, ridge, relift, bilinear=False, extra=extra)


def fit_bilinear_edmd(y_TxN, u_Tm1xM, *, rank: int | None = None, degree: int | None = None,
                      ridge: float | None = None, relift: bool = False, extra=()) -> BilinearEDMDModel:
    """Fit Koopman bilinear EDMD ``psi+ = A psi + sum_i u_i B_i psi`` (args as fit_edmdc)."""
    return _fit_edmd(y_TxN, u_Tm1xM, rank, degree, ridge, relift, bilinear=True, extra=extra)


def fit_persistence(y_TxN, u_Tm1xM, extra=()) -> PersistenceModel:
    """Fit the persistence peer ``y_k = y0`` (only the shapes are used)."""
    y, u = _as_training(y_TxN, u_Tm1xM)
    return PersistenceModel(n_channels=y.shape[1], n_inputs=u.shape[1])


PEERS: Mapping[str, Callable[[np.ndarray, np.ndarray], Model]] = {
    "dmdc": fit_dmdc,
    "edmdc": fit_edmdc,
    "bilinear_edmd": fit_bilinear_edmd,
    "edmdc_relift": functools.partial(fit_edmdc, relift=True),
    "bilinear_edmd_relift": functools.partial(fit_bilinear_edmd, relift=True),
    "persistence": fit_persistence,
}
