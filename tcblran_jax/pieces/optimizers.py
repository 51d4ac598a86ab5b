"""Optimisers (`train.optimizer`): how a clipped gradient becomes an update. The trainer keeps
global-norm clipping (`train.grad_clip`) before it, the learning-rate schedule (`train.lr`,
`train.lr_decay`, `train.decay_epochs`) inside it, and the parameter average after it.

- `AdamW` (the paper's): `optax.adamw` at the schedule with `train.weight_decay`.
- `Optax`: any optax optimiser by its name (`name: lion`, `options: {b1: 0.95}`), at the schedule;
  `train.weight_decay` is passed to one that takes a weight decay.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect


def _optax():
    """optax, imported when an optimiser is built: loading a model (no training) never imports it."""
    return importlib.import_module("optax")


@dataclasses.dataclass(frozen=True)
class Optimizer:
    """`transform(step_cfg, schedule) -> optax.GradientTransformation`; `schedule(count)` is the
    learning rate at optimiser step `count`, `step_cfg` the `train.StepConfig` (its values traced)."""

    def transform(self, step_cfg, schedule) -> "optax.GradientTransformation":  # noqa: F821
        raise NotImplementedError


@dataclasses.dataclass(frozen=True)
class AdamW(Optimizer):
    """The paper's AdamW."""

    def transform(self, step_cfg, schedule):
        return _optax().adamw(schedule, weight_decay=step_cfg.weight_decay)


@dataclasses.dataclass(frozen=True)
class Optax(Optimizer):
    """`optax.<name>(learning_rate=schedule, **options)` (and `weight_decay` where it takes one)."""

    name: str = "adam"
    options: tuple = ()  # `{option: value}` in a config; kept as sorted pairs (hashable)

    def __post_init__(self):
        options = self.options.items() if isinstance(self.options, dict) else self.options
        object.__setattr__(self, "options", tuple(sorted((str(k), v) for k, v in options)))
        factory = getattr(_optax(), self.name, None) if isinstance(self.name, str) and not self.name.startswith("_") else None
        if not callable(factory) or "learning_rate" not in inspect.signature(factory).parameters:
            raise ValueError(f"name={self.name!r} is not an optax optimiser taking a learning_rate")

    def transform(self, step_cfg, schedule):
        factory = getattr(_optax(), self.name)
        options = dict(self.options)
        if "weight_decay" in inspect.signature(factory).parameters and "weight_decay" not in options:
            options["weight_decay"] = step_cfg.weight_decay
        return factory(learning_rate=schedule, **options)
