"""The control study of one trained run: every controller on one task, closed loop on the true
plant, scored against doing nothing (the `experiments.control` command).

Controllers: `oracle` (MPC on the true dynamics, the upper bound), `edmdc` and `bilinear_edmd`
(MPC on the classical Koopman predictors fitted on the run's training data), the run's model per
seed (named as the model) and, for a run that predicts with a seed ensemble, that ensemble
(`<model>_<ensemble>`), and `none` (u = 0). With `Setting.choice`, each seed's controller is the one
chosen by closed loops on validation states (`control_choice`), named `<model>_chosen`, in place of
the seed's trained model.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from tcblran_jax import control as control_lib
from tcblran_jax import data as data_lib
from tcblran_jax import peers
from tcblran_jax import run as run_lib
from tcblran_jax import systems as systems_lib
from tcblran_jax.choices import Split
from tcblran_jax.config import ConfigError
from tcblran_jax.control.mpc import MPC, plan
from tcblran_jax.evaluate import json_list, stats
from tcblran_jax.learned import LearnedModel
from tcblran_jax.loading import from_run, read_results
from tcblran_studies.control_choice import CHOSEN, Choice, check_disjoint, choose, initial_params

_plan = jax.jit(plan, static_argnums=0)  # one compile per controller shape, across runs


@dataclasses.dataclass(frozen=True)
class Setting:
    """What one control study runs: the task, the controller, the measurement and the table's size."""

    task: control_lib.Task
    mpc: MPC
    snr_db: float | None = None  # measurement noise; None: clean
    num_ics: int | None = None  # the first N initial states of the split (None: all)
    steps: int | None = None  # control steps (None: the test trajectories' length)
    seeds: int | None = None  # the first S model seeds run per seed (None: all; an ensemble uses all)
    timed_solves: int = 50
    split: Split = Split.test  # whose trajectories give the initial states and references
    anchors: bool = True  # run the oracle and the classical peers (a grid runs them once per training data)
    choice: Choice | None = None  # each seed's controller chosen by validation closed loops (`<model>_chosen`)


@dataclasses.dataclass(frozen=True)
class Problem:
    """A run's plant, initial states and reference, and the predictors to control it with."""

    plant: control_lib.Plant
    x0: np.ndarray
    reference: np.ndarray
    controllers: dict  # name -> Predictor
    info: dict
    model: LearnedModel
    choice: dict | None = None  # the choice's record, where the setting makes one


def problem(run_dir: str, setting: Setting, allowed_targets=()) -> Problem:
    """Everything the study of `run_dir` needs, rebuilt from its recorded config and checkpoint."""
    results = read_results(run_dir)
    cfg = run_lib.recorded_config(results, allowed_targets)
    if cfg.system.name == "from_file" and cfg.system._target_ is None:
        raise ConfigError(f"run_dir={run_dir!r} trained on a data file: this study needs the true system as the plant; "
                          "control your own plant from Python with tj.Controller (docs/control.md, 'Your own plant')")
    dataset = run_lib.rebuild_dataset(results, str(setting.split), allowed_targets=allowed_targets)
    system = systems_lib.make_system(cfg.system.name, cfg.system.params, cfg.system._target_)
    model = from_run(run_dir, results, allowed_targets)
    if model.input_dim != system.input_dim:
        raise ConfigError(f"the model of {run_dir!r} has {model.input_dim} inputs, the plant {system.name!r} "
                          f"{system.input_dim}")
    held = None if setting.choice is None else choice_states(results, dataset, setting, allowed_targets)
    plant, x0, reference = task_states(dataset, system, setting, slice(setting.num_ics))
    info = {"run_dir": os.path.abspath(run_dir), "system": cfg.system.name, "noise": cfg.noise.name,
            "model": cfg.model.name, "experiment": cfg.experiment, "train_u_max": cfg.system.u_max}
    chosen, record = (None, None) if held is None else chosen_model(results, dataset, held, system, model, setting,
                                                                     allowed_targets)
    found = controllers(dataset, system, model, cfg, setting.seeds, setting.anchors, chosen)
    return Problem(plant, x0, reference, found, info, model, record)


def task_states(dataset, system, setting: Setting, rows: slice) -> tuple:
    """The plant, the initial states and the reference of `setting`'s task from the `rows` of
    `dataset`'s evaluation trajectories."""
    eval_x = dataset.eval_y @ dataset.state_basis
    eval_x = eval_x[rows, : None if setting.steps is None else setting.steps + 1]
    reference = control_lib.reference(setting.task, system, eval_x)
    noise_std = 0.0 if setting.snr_db is None else float(np.sqrt(data_lib.noise_variance(dataset.eval_y, setting.snr_db)))
    return control_lib.Plant(system, dataset.state_basis, dataset.dt, noise_std=noise_std), eval_x[:, 0], reference


def choice_states(results: dict, dataset, setting: Setting, allowed_targets):
    """The validation dataset the choice's states come from, refused where they are too few or
    where the study scores them too (before anything is computed on them)."""
    split = Split.validation
    held = dataset if setting.split == split else run_lib.rebuild_dataset(results, str(split), allowed_targets)
    check_disjoint(setting.choice, held.eval_y.shape[0], setting.num_ics, setting.split == split)
    return held


def chosen_model(results: dict, dataset, held, system, model: LearnedModel, setting: Setting, allowed_targets) -> tuple:
    """The studied seeds' parameters chosen by closed loops on the last `choice.ics` states of the
    validation dataset `held` (`control_choice`), and the choice's record with its wall time."""
    start = time.perf_counter()
    available = held.eval_y.shape[0]
    validation = task_states(held, system, setting, slice(available - setting.choice.ics, None))
    initial = initial_params(results, dataset, model, allowed_targets)
    chosen, record = choose(setting.choice, setting.mpc, setting.task, model, initial,
                            seed_members(model, setting.seeds), validation)
    return chosen, record | {"split": str(Split.validation), "wall_s": time.perf_counter() - start}


def controllers(dataset, system, model, cfg, seeds: int | None, anchors: bool = True,
                chosen: LearnedModel | None = None) -> dict:
    """The predictors of the study, by name (see the module docstring); without the oracle and the
    classical peers unless `anchors`; with `chosen` (`chosen_model`'s seeds), those as
    `<model>_chosen` in place of the seeds' own."""
    Q = dataset.state_basis
    out = anchor_controllers(dataset, system) if anchors else {}
    if chosen is None:
        members = np.asarray(seed_members(model, seeds))
        per_seed = control_lib.learned_predictor(model, Q)
        out[cfg.model.name] = dataclasses.replace(per_seed, params=jax.tree.map(lambda a: a[members], per_seed.params),
                                                  members=len(members))
    if cfg.model.ensemble != "none":
        out[f"{cfg.model.name}_{cfg.model.ensemble}"] = control_lib.learned_predictor(model, Q, str(cfg.model.ensemble))
    if chosen is not None:
        out[f"{cfg.model.name}{CHOSEN}"] = control_lib.learned_predictor(chosen, Q)
    return out


def seed_members(model: LearnedModel, seeds: int | None) -> list[int]:
    """The seeds controlled one by one: the first `seeds` (None: all) that did not diverge in
    training (all of them if every one did, as the ensembles do)."""
    first = range(model.num_seeds if seeds is None else min(seeds, model.num_seeds))
    kept = [s for s in first if s in model.kept]
    return kept or list(first)


def divergence_note(model: LearnedModel) -> str | None:
    """What the study says of seeds that diverged in training (None where none did)."""
    gone = model.diverged_seeds
    if not gone:
        return None
    if len(gone) == model.num_seeds:
        return "every seed diverged in training: the learned controllers use them all"
    return f"seeds {gone} diverged in training and are left out of the learned controllers"


def anchor_controllers(dataset, system) -> dict:
    """The oracle and the classical Koopman MPCs, fitted on the training data: the same for every
    run trained on that data."""
    Q = dataset.state_basis
    fitted = {name: peers.PEERS[name](dataset.y_train, dataset.u_train, extra=dataset.extra_train)
              for name in ("edmdc", "bilinear_edmd")}
    return {"oracle": control_lib.oracle_predictor(system, Q, dataset.dt),
            **{name: control_lib.peer_predictor(m, Q) for name, m in fitted.items()}}


def study(run_dir: str, setting: Setting, allowed_targets=()) -> dict:
    """Run every controller of `run_dir` on `setting` and score it: the results block, the closed
    loops' states by controller, and the reference."""
    t0 = time.perf_counter()
    prob = problem(run_dir, setting, allowed_targets)
    steps = prob.reference.shape[1] - 1
    free = control_lib.free_response(prob.plant, prob.x0, steps)
    free_error, free_vs_time = control_lib.task_errors(setting.task, free, prob.reference)
    no_input = np.zeros((prob.x0.shape[0], steps, prob.plant.system.input_dim))
    methods = {"none": score(free_error, free_vs_time, free_error, no_input, setting.mpc.u_max)}
    trajectories = {"none": free}
    for name, predictor in prob.controllers.items():
        trajectories[name], methods[name] = run_controller(setting, prob, predictor, free_error)
    note = divergence_note(prob.model)
    if note:
        logging.getLogger("tcblran_jax").warning("%s: %s", run_dir, note)
    chosen = {} if prob.choice is None else {"choice": prob.choice}
    return {"run": prob.info | {"diverged": note}, **chosen, **setting_fields(setting), "anchors": setting.anchors,
            "num_ics": int(prob.x0.shape[0]), "steps": steps, "methods": methods, "wall_s": time.perf_counter() - t0,
            "backend": jax.default_backend()}, trajectories, prob.reference


def setting_fields(setting: Setting) -> dict:
    """What a study records of its setting, beside the choice's record: the task, the controller,
    the measurement noise, the split and the sizes asked for (None: all)."""
    return {"task": str(setting.task), "mpc": dataclasses.asdict(setting.mpc), "snr_db": setting.snr_db,
            "split": str(setting.split),
            "asked": {"num_ics": setting.num_ics, "steps": setting.steps, "seeds": setting.seeds}}


def run_controller(setting: Setting, prob: Problem, predictor, free_error) -> tuple[np.ndarray, dict]:
    """One controller's closed loops from every initial state: their states and their scores."""
    start = time.perf_counter()
    loop = control_lib.closed_loop(setting.mpc, predictor, prob.plant, prob.x0, prob.reference)
    wall = time.perf_counter() - start
    error, vs_time = control_lib.task_errors(setting.task, loop.x, prob.reference)
    return loop.x, score(error, vs_time, free_error, loop.u, setting.mpc.u_max) | {
        "members": predictor.members, "loop_wall_s": wall, "iterations_per_step": quantiles(loop.iterations),
        "solve_ms": timed_solves(setting, predictor, prob, loop, setting.timed_solves)}


def score(error, vs_time, free_error, u, u_max: float) -> dict:
    """A controller's scores: its error, the error relative to no control per initial state (1: no
    better than doing nothing, 0: perfect), the error vs time and the input-bound violations."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.asarray(error) / free_error
    return {"error": stats(error), "relative_to_none": stats(ratio),
            "per_ic": [json_list(row) for row in np.asarray(error).reshape(-1, error.shape[-1])],
            "error_vs_time_median": json_list(np.median(vs_time.reshape(-1, vs_time.shape[-1]), axis=0)),
            "bound_violations": int(np.sum(np.abs(u) > u_max)), "max_abs_u": float(np.max(np.abs(u)))}


def quantiles(a) -> dict:
    a = np.asarray(a, np.float64).ravel()
    return {"median": float(np.median(a)), "p95": float(np.quantile(a, 0.95))}


def timed_solves(setting: Setting, predictor, prob: Problem, loop, count: int) -> dict:
    """Median and p95 milliseconds of one compiled solve (one model, one state), replayed along
    the first closed loop with its warm starts."""
    if predictor.members is not None:
        predictor = predictor.member(0)
        loop = control_lib.ClosedLoop(*(a[0] for a in loop))
    H = setting.mpc.horizon
    with jax.enable_x64(True):
        solve = functools.partial(_plan, setting.mpc, predictor)
        ref = np.concatenate([prob.reference[0], np.repeat(prob.reference[0, -1:], H, axis=0)])
        Q = prob.plant.state_basis
        warm, u_prev, times = np.zeros((H, predictor.input_dim)), np.zeros(predictor.input_dim), []
        for k in range(min(count + 1, loop.u.shape[1])):
            args = [jnp.asarray(a) for a in (loop.x[0, k] @ Q.T, ref[k + 1 : k + 1 + H], u_prev, warm)]
            start = time.perf_counter()
            u_plan, _ = jax.block_until_ready(solve(*args))
            if k:  # the first call compiles
                times.append(1e3 * (time.perf_counter() - start))
            warm, u_prev = np.concatenate([u_plan[1:], u_plan[-1:]]), np.asarray(loop.u[0, k])
    return quantiles(times)

