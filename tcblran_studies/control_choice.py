"""Each model seed's controller chosen by closed loops on validation states (docs/control_learning.md §6).

The candidates of a seed are blends `(1 - a) theta_0 + a theta` of its initial parameters `theta_0`
(for `model.operator.start=classical`, the EDMDc fit with the learned part at zero) and the ones
training kept, `theta`, for each `a` in `Choice.blend`: weight-space ensembling of a start and its
fine-tuning (WiSE-FT, Wortsman et al. 2022). Each candidate controls the last `Choice.ics` initial
states of the run's validation split on the true plant, in the study's task, and the seed keeps the
one of lowest median error relative to no control (ties: the earlier in `blend`). Choosing the model
by its closed loop, not its open-loop error: identification for control (Gevers 2005),
performance-oriented model learning for MPC (Piga, Forgione, Formentin and Bemporad 2019).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from tcblran_jax import control as control_lib
from tcblran_jax import run as run_lib
from tcblran_jax import trainer as trainer_lib
from tcblran_jax.config import ConfigError
from tcblran_jax.learned import LearnedModel

CHOSEN = "_chosen"  # a chosen controller is named `<model>_chosen`, its study's folder `<run>_<task>_chosen`


@dataclasses.dataclass(frozen=True)
class Choice:
    """The candidates' blend weights (0: the initial parameters, 1: the trained ones) and how many
    validation initial states, the split's last, choose among them."""

    blend: tuple[float, ...] = (0.0, 0.5, 1.0)
    ics: int = 10

    def __post_init__(self):
        blend = tuple(float(a) for a in self.blend)
        if not blend or len(set(blend)) < len(blend) or not all(0.0 <= a <= 1.0 for a in blend):
            raise ConfigError(f"control.choose_blend={list(self.blend)} must be distinct weights in [0, 1], at least "
                              "one (0: the run's initial parameters, 1: its trained ones)")
        if self.ics < 1:
            raise ConfigError(f"control.choose_ics={self.ics} must be >= 1")
        object.__setattr__(self, "blend", blend)


def check_disjoint(choice: Choice, available: int, scored: int | None, scores_validation: bool) -> None:
    """Refuse a choice that needs more validation states than the run has, or that would choose on
    states the study also scores (a validation study of its first `scored`)."""
    if choice.ics > available:
        raise ConfigError(f"control.choose_ics={choice.ics} exceeds the run's {available} validation initial states")
    scored = available if scored is None else min(scored, available)
    if scores_validation and scored + choice.ics > available:
        raise ConfigError(f"control.choose_ics={choice.ics} would choose on states this validation study scores (its "
                          f"first {scored} of {available}): set control.num_ics <= {available - choice.ics}")


def initial_params(results: dict, dataset, model: LearnedModel, allowed_targets=()):
    """The run's per-seed parameters before its first step, derived again as training derived them
    (its recorded config, its training data, its seeds' keys). Refused where the pieces fitted on
    the data do not come out as the run recorded them."""
    cfg = run_lib.recorded_config(results, allowed_targets)
    spec, start = run_lib.fitted_model(cfg, dataset)
    if spec != model.spec:
        raise ConfigError("the run's pieces, fitted again on its training data, differ from the ones it recorded (a "
                          "run of another version of this package?): control.choose cannot derive its initial "
                          "parameters; study it without control.choose")
    state = trainer_lib.fresh_state(cfg, run_lib.step_config(cfg, dataset, spec), start)
    return jax.tree.map(jnp.asarray, state.params)


def blends(initial, trained, members, blend: tuple[float, ...]):
    """Stacked candidates, member-major: index `i * len(blend) + k` is `(1 - a_k) initial + a_k trained`
    of member `members[i]` (exactly `initial` at 0 and `trained` at 1)."""
    idx = np.asarray(members)

    def one(a0, a1):
        a0, a1 = a0[idx], a1[idx]
        mixed = jnp.stack([(1.0 - a) * a0 + a * a1 for a in blend], axis=1).astype(a1.dtype)
        return mixed.reshape(-1, *a1.shape[1:])

    return jax.tree.map(one, initial, trained)


def distinct(initial, trained, members, K: int) -> list[int]:
    """The candidates worth a closed loop: all K of a member whose training moved its parameters,
    only the first of one that kept its initial parameters (its blends are all the same)."""
    pairs = [(np.asarray(a0), np.asarray(a1)) for a0, a1 in zip(jax.tree.leaves(initial), jax.tree.leaves(trained))]
    moved = [any(not np.array_equal(a0[s], a1[s]) for a0, a1 in pairs) for s in members]
    return [i * K + k for i, m in enumerate(moved) for k in (range(K) if m else range(1))]


def validation_errors(mpc, task, predictor, plant, x0, reference) -> np.ndarray:
    """Each member's median closed-loop error relative to no control over `x0`'s states (inf where undefined)."""
    steps = reference.shape[1] - 1
    free_error, _ = control_lib.task_errors(task, control_lib.free_response(plant, x0, steps), reference)
    loop = control_lib.closed_loop(mpc, predictor, plant, x0, reference)
    error, _ = control_lib.task_errors(task, loop.x, reference)
    with np.errstate(divide="ignore", invalid="ignore"):
        median = np.median(np.asarray(error) / free_error, axis=-1)
    return np.where(np.isfinite(median), median, np.inf)


def choose(choice: Choice, mpc, task, model: LearnedModel, initial, members, validation) -> tuple[LearnedModel, dict]:
    """`members`' chosen parameters as a model of `len(members)` seeds, and the choice's record (an
    undefined error, a blown-up loop, as None). `validation = (plant, x0, reference)`: the choice's states."""
    K = len(choice.blend)
    stacked = blends(initial, model.params, members, choice.blend)
    run = distinct(initial, model.params, members, K)
    candidates = dataclasses.replace(model, params=jax.tree.map(lambda a: a[np.asarray(run)], stacked),
                                     diverged=(False,) * len(run))
    plant, x0, reference = validation
    predictor = control_lib.learned_predictor(candidates, plant.state_basis)
    errors = np.full(len(members) * K, np.nan)
    errors[run] = validation_errors(mpc, task, predictor, plant, x0, reference)
    errors = errors.reshape(len(members), K)
    errors = np.where(np.isnan(errors), errors[:, :1], errors)  # a member that did not move: its one loop
    picked = np.argmin(errors, axis=1)  # the first of equal errors: the earlier weight
    rows = np.arange(len(members)) * K + picked
    chosen = dataclasses.replace(model, params=jax.tree.map(lambda a: a[rows], stacked),
                                 diverged=(False,) * len(members))
    record = {"blend": list(choice.blend), "ics": int(x0.shape[0]), "members": [int(s) for s in members],
              "closed_loops": len(run), "validation_relative_to_none": [[float(e) if np.isfinite(e) else None for e in row] for row in errors],
              "chosen_blend": [choice.blend[k] for k in picked]}
    return chosen, record
