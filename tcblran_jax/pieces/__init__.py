"""The model's pluggable pieces (docs/extending.md): what the latent contains (a `Lift`), how it is
read out (a `Readout`), how its operators `A~, B~_i` are obtained (an `Operator`), extra loss
terms (a `Term`), and how training turns gradients into updates (an `Optimizer`).

A piece is a frozen dataclass, so it is hashable and lives in the static `ModelSpec` (a jit
static); its methods are pure functions of the spec, its own parameters and arrays, so a model
built from pieces jits, vmaps over seeds and checkpoints like the paper's. A config names a piece
with Hydra's `_target_` (`model.lift`, `model.readout`, `model.operator`, `model.terms.NAME`,
`train.optimizer`); the paper's BLRAN / tcBLRAN are the defaults (`MLPLift`, `MLPReadout`,
`FreeOperator`, no terms, `AdamW`).

A recorded config (a run folder, an export) is untrusted: only the pieces of this package are
built from it, unless the caller trusts a target by name (`allow_target=[...]`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from tcblran_jax.pieces.base import Encoded, FitData, Lift, Operator, Readout, Term
from tcblran_jax.pieces.lifts import DictionaryLift, MLPLift
from tcblran_jax.pieces.operators import FreeOperator, LeastSquaresOperator
from tcblran_jax.pieces.optimizers import AdamW, Optax, Optimizer
from tcblran_jax.pieces.readouts import LinearReadout, MLPReadout
from tcblran_jax.pieces.terms import InputCorrelation

_PIECES = (MLPLift, DictionaryLift, MLPReadout, LinearReadout, FreeOperator, LeastSquaresOperator, InputCorrelation,
           AdamW, Optax)
PUBLIC = {cls: f"{__name__}.{cls.__qualname__}" for cls in _PIECES}  # how a record names a built-in piece
BUILT_IN = {**{name: cls for cls, name in PUBLIC.items()},
            **{f"{cls.__module__}.{cls.__qualname__}": cls for cls in _PIECES}}  # the names a config may give them
DEFAULTS = {"lift": MLPLift(), "readout": MLPReadout(), "operator": FreeOperator(), "optimizer": AdamW()}

__all__ = ["BUILT_IN", "DEFAULTS", "AdamW", "DictionaryLift", "Encoded", "FitData", "FreeOperator", "InputCorrelation",
           "LeastSquaresOperator", "Lift", "LinearReadout", "MLPLift", "MLPReadout", "Operator", "Optax", "Optimizer",
           "PieceError", "Readout", "Term", "build", "record"]


class PieceError(ValueError):
    """A piece that cannot be built, naming the config key."""


def target_of(piece) -> str:
    """The `_target_` naming `piece`'s class (a built-in's public name)."""
    cls = type(piece)
    return PUBLIC.get(cls, f"{cls.__module__}.{cls.__qualname__}")


def record(piece) -> dict:
    """A piece as a config node: its `_target_` and its fields (plain values)."""
    return {"_target_": target_of(piece), **{f.name: _plain(getattr(piece, f.name)) for f in dataclasses.fields(piece)}}


def _plain(value):
    return list(value) if isinstance(value, tuple) else value


def build(node: Mapping[str, Any] | None, kind: type, where: str, trusted: bool | tuple = ()):
    """The piece a config node names (`{_target_: ..., options}`), an instance of `kind`.

    `trusted`: True for the user's own config (any importable target); else the targets (besides
    this package's pieces) a recorded config may name. Options are plain values: a nested
    `_target_` is refused, and Hydra builds nothing nested (`_recursive_=False`).
    """
    from tcblran_jax.systems import check_plain

    if node is None:
        return None
    if not isinstance(node, Mapping) or not isinstance(node.get("_target_"), str):
        raise PieceError(f"{where}: expected a mapping with a _target_ naming a {kind.__name__}, got {node!r}")
    target, options = node["_target_"], {k: v for k, v in node.items() if k != "_target_"}
    try:
        check_plain(options, where)
    except ValueError as err:
        raise PieceError(str(err)) from None
    if target not in BUILT_IN and trusted is not True and target not in trusted:
        raise PieceError(f"{where}._target_={target!r} is not a piece of this package and the run names it: "
                         f"allow it explicitly if you trust it (allow_target=[{target}])")
    piece = _instantiate(target, options, where)
    if not isinstance(piece, kind):
        raise PieceError(f"{where}._target_={target!r} gave a {type(piece).__name__}, not a {kind.__name__}")
    return piece


def _instantiate(target: str, options: dict, where: str):
    from hydra.utils import instantiate

    try:
        return instantiate({"_target_": target, **options}, _recursive_=False, _convert_="all")
    except Exception as err:  # an import failure, a bad option (the dataclass's own checks): one line with its cause
        cause = err.__cause__ or err
        text = "; ".join(line.strip() for line in str(cause).splitlines() if line.strip())
        raise PieceError(f"{where}: {target} cannot be built with {options}: {type(cause).__name__}: {text}") from None
