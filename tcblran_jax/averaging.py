"""An exponential moving average of the parameters, as the last link of the optax chain.

Hand-written because optax has no parameter average: `optax.ema` averages the *updates*. This one
averages the parameters the updates produce, so it must come last in the chain. The average is
optimiser state, so it is checkpointed, resumed, vmapped and frozen on divergence with the rest.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import optax


class AverageState(NamedTuple):
    average: Any  # the parameters' moving average (a pytree like the parameters)


def parameter_average(decay: float) -> optax.GradientTransformation:
    """`average <- decay * average + (1 - decay) * new_params` after every step, from the initial parameters."""

    def init(params):
        return AverageState(jax.tree.map(lambda p: p.copy(), params))

    def update(updates, state, params):
        new = optax.apply_updates(params, updates)
        average = jax.tree.map(lambda a, p: decay * a + (1.0 - decay) * p, state.average, new)
        return updates, AverageState(average)

    return optax.GradientTransformation(init, update)


def averaged(opt_state) -> Any | None:
    """The parameter average held in a chain's optimiser state, or None if it holds none."""
    return next((s.average for s in opt_state if isinstance(s, AverageState)), None)


def replace_average(opt_state, average):
    """A chain's optimiser state with its parameter average replaced by `average`."""
    return type(opt_state)(AverageState(average) if isinstance(s, AverageState) else s for s in opt_state)
