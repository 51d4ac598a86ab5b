"""The classical peers' fitted models (DMDc, EDMDc, bilinear EDMD, persistence) and their
open-loop prediction, numpy only.

``predict(model, y0, u)`` maps initial observations (N, n) and input sequences (N, K, m) to
open-loop predictions (N, K + 1, n); index 0 is ``y0`` seen through the model's projection.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from typing import Callable, Mapping

import numpy as np


# --------------------------------------------------------------------------- models


def readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclasses.dataclass(frozen=True, eq=False)
class DMDcModel:
    """DMDc in a POD basis: ``z = basis.T y``, ``z+ = A z + B u``, ``y = basis z``.

    Fields: basis (n, r), A (r, r), B (r, m), rank, ridge, cv_mse (nan if not CV).
    """

    basis: np.ndarray
    A: np.ndarray
    B: np.ndarray
    rank: int
    ridge: float
    cv_mse: float = math.nan

    @property
    def n_channels(self) -> int:
        return self.basis.shape[0]

    @property
    def n_inputs(self) -> int:
        return self.B.shape[1]


@dataclasses.dataclass(frozen=True, eq=False)
class EDMDcModel:
    """EDMDc: ``z = (y - mean) @ basis / scale``, ``psi = dict(z)``, ``psi+ = A psi + B u``.

    Fields: mean (n,), basis (n, r), scale, A (p, p), B (p, m), rank, degree,
    ridge, relift, cv_mse.  ``p = comb(rank + degree, degree)``; psi[0] == 1,
    psi[1:1 + rank] == z.
    """

    mean: np.ndarray
    basis: np.ndarray
    scale: float
    A: np.ndarray
    B: np.ndarray
    rank: int
    degree: int
    ridge: float
    relift: bool = False
    cv_mse: float = math.nan

    @property
    def n_channels(self) -> int:
        return self.basis.shape[0]

    @property
    def n_inputs(self) -> int:
        return self.B.shape[1]


@dataclasses.dataclass(frozen=True, eq=False)
class BilinearEDMDModel(EDMDcModel):
    """Koopman bilinear EDMD: ``psi+ = A psi + sum_i u_i B[i] psi`` (the fields and lift of EDMDc;
    B is (m, p, p))."""

    @property
    def n_inputs(self) -> int:
        return self.B.shape[0]


@dataclasses.dataclass(frozen=True)
class PersistenceModel:
    """Predicts ``y_k = y0`` for every step k."""

    n_channels: int
    n_inputs: int


Model = DMDcModel | EDMDcModel | BilinearEDMDModel | PersistenceModel


# --------------------------------------------------------------------------- validation


def check_finite(name: str, a: np.ndarray) -> None:
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains non-finite values (nan or inf)")


def as_test(model: Model, y0, u) -> tuple[np.ndarray, np.ndarray]:
    """Validate test inputs: y0 (N, n), u (N, K, m) matching the model."""
    y0 = np.asarray(y0, dtype=float)
    u = np.asarray(u, dtype=float)
    n, m = model.n_channels, model.n_inputs
    if y0.ndim != 2 or y0.shape[1] != n:
        raise ValueError(f"y0 must have shape (N, {n}); got {y0.shape}")
    if u.ndim != 3 or u.shape[0] != y0.shape[0] or u.shape[2] != m:
        raise ValueError(f"u must have shape ({y0.shape[0]}, K, {m}); got {u.shape}")
    check_finite("y0", y0)
    check_finite("u", u)
    return y0, u


# --------------------------------------------------------------------------- dictionary


def n_dictionary_terms(rank: int, degree: int) -> int:
    """Number of monomials of ``rank`` variables up to ``degree`` (constant included)."""
    return math.comb(rank + degree, degree)


@functools.lru_cache(maxsize=None)
def _dictionary_plan(rank: int, degree: int) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """For each degree d >= 2: (index of the parent in the degree d-1 block, variable)."""
    prev = list(itertools.combinations_with_replacement(range(rank), 1))
    plan = []
    for d in range(2, degree + 1):
        index = {t: j for j, t in enumerate(prev)}
        cur = list(itertools.combinations_with_replacement(range(rank), d))
        parents = np.array([index[t[:-1]] for t in cur], dtype=np.intp)
        variables = np.array([t[-1] for t in cur], dtype=np.intp)
        plan.append((parents, variables))
        prev = cur
    return tuple(plan)


def monomial_dictionary(z_NxR: np.ndarray, degree: int) -> np.ndarray:
    """All monomials of z up to ``degree``: (N, p) = [1, z, degree-2 terms, ...]."""
    z = np.asarray(z_NxR, dtype=float)
    blocks = [np.ones((z.shape[0], 1)), z]
    cur = z
    for parents, variables in _dictionary_plan(z.shape[1], degree):
        cur = cur[:, parents] * z[:, variables]
        blocks.append(cur)
    return np.concatenate(blocks, axis=1)


# --------------------------------------------------------------------------- predict


def _predict_dmdc(model: DMDcModel, y0: np.ndarray, u: np.ndarray) -> np.ndarray:
    z = y0 @ model.basis
    zs = [z]
    for k in range(u.shape[1]):
        z = z @ model.A.T + u[:, k] @ model.B.T
        zs.append(z)
    return np.stack(zs, axis=1) @ model.basis.T


def _predict_edmd(model: EDMDcModel | BilinearEDMDModel, y0, u) -> np.ndarray:
    r, p = model.rank, model.A.shape[0]
    bilinear = isinstance(model, BilinearEDMDModel)
    if bilinear:  # b_stack[q, i * p + j] = B[i, j, q]
        b_stack = model.B.transpose(2, 0, 1).reshape(p, -1)
    z = (y0 - model.mean) @ model.basis / model.scale
    psi = monomial_dictionary(z, model.degree)
    zs = [z]
    for k in range(u.shape[1]):
        uk = u[:, k]
        nxt = psi @ model.A.T
        if bilinear:
            nxt = nxt + np.einsum("nm,nmp->np", uk, (psi @ b_stack).reshape(-1, uk.shape[1], p))
        else:
            nxt = nxt + uk @ model.B.T
        z = nxt[:, 1 : 1 + r]
        psi = monomial_dictionary(z, model.degree) if model.relift else nxt
        zs.append(z)
    return model.mean + (np.stack(zs, axis=1) @ model.basis.T) * model.scale


def _predict_persistence(model: PersistenceModel, y0, u) -> np.ndarray:
    return np.repeat(y0[:, None, :], u.shape[1] + 1, axis=1)


_PREDICTORS: Mapping[type, Callable] = {
    DMDcModel: _predict_dmdc,
    EDMDcModel: _predict_edmd,
    BilinearEDMDModel: _predict_edmd,
    PersistenceModel: _predict_persistence,
}


def predict(model: Model, y0_NxN, u_NxKxM) -> np.ndarray:
    """Open-loop prediction of any peer.

    Args:
      model: a fitted peer (DMDcModel, EDMDcModel, BilinearEDMDModel, PersistenceModel).
      y0_NxN: initial observations (N, n).
      u_NxKxM: input sequences (N, K, m).
    Returns:
      (N, K + 1, n) predictions; index 0 is y0 through the model's projection.
    """
    predictor = _PREDICTORS.get(type(model))
    if predictor is None:
        raise TypeError(f"model must be one of {[t.__name__ for t in _PREDICTORS]}; got {type(model)}")
    y0, u = as_test(model, y0_NxN, u_NxKxM)
    return predictor(model, y0, u)


def dmdc_operators(model: DMDcModel) -> tuple[np.ndarray, np.ndarray]:
    """Full-space DMDc operators: A (n, n) = basis A basis.T and B (n, m) = basis B."""
    return model.basis @ model.A @ model.basis.T, model.basis @ model.B
