"""One run, end to end: config -> dataset -> training (with checkpoints) -> evaluation -> results.json.

`results.json` holds only what the computation determines (bit-identical across a resume); wall
times go to `timing.json`.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import logging
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from omegaconf import OmegaConf

from tcblran_jax import atomic
from tcblran_jax import checkpoint as ckpt_lib
from tcblran_jax import chunks as chunks_lib
from tcblran_jax import claim as claim_lib
from tcblran_jax import config as config_lib
from tcblran_jax import data as data_lib
from tcblran_jax import evaluate as eval_lib
from tcblran_jax import episodes as episodes_lib
from tcblran_jax import failures
from tcblran_jax import folder as folder_lib
from tcblran_jax import identity
from tcblran_jax import loading as loading_lib
from tcblran_jax import loggers as loggers_lib
from tcblran_jax import losses as losses_lib
from tcblran_jax import model as model_lib
from tcblran_jax import pieces
from tcblran_jax import streaming
from tcblran_jax import systems as systems_lib
from tcblran_jax import train as train_lib
from tcblran_jax import trainer as trainer_lib
from tcblran_jax import windows as windows_lib
from tcblran_jax.choices import Ensemble, Logger, Split

log = logging.getLogger("tcblran_jax")

RESULTS = loading_lib.RESULTS
TIMING = "timing.json"
CONFIG = "config.yaml"


def build_dataset(cfg: config_lib.Config, split: str | None = None) -> data_lib.Dataset:
    """The dataset of a config (data seed `data.seed`), for `split` (default `data.split`)."""
    s, d = cfg.system, cfg.data
    key = jax.random.key(d.seed)
    if s.name == "from_file":  # episodes: see files.file_dataset; validation holds out the last one
        if (split or d.split) == "validation" and d.split != "validation":
            raise config_lib.ConfigError("a from_file run with data.split=test trained on every episode: it has no "
                                         "validation split (train with data.split=validation)")
        return episodes_lib.file_dataset(
            d.path, key=key, n_train=s.n_train, snr_db=cfg.noise.snr_db,
            per_channel_scaling=d.per_channel_scaling, min_samples=max(cfg.model.k_m, cfg.model.k_tm) + 1,
            split=split or d.split, eval_steps=d.eval_steps, stop=cfg.train.early_stopping,
        )
    system = simulated_system(cfg)
    if len(s.x0) != system.state_dim:
        raise config_lib.ConfigError(f"system.x0 has {len(s.x0)} entries, system {system.name!r} has {system.state_dim} states")
    try:
        return data_lib.simulated_dataset(
            system, key=key, dt=s.dt, num_samples=s.num_samples, x0=s.x0, u_max=s.u_max, hold=s.hold,
            n_train=s.n_train, lift_dim=s.lift_dim, snr_db=cfg.noise.snr_db,
            per_channel_scaling=d.per_channel_scaling, num_eval=d.num_eval, eval_steps=d.eval_steps,
            eval_ics=d.eval_ics, split=split or d.split, train_trajectories=d.train_trajectories,
            stop_trajectories=int(cfg.train.early_stopping), signal=str(s.signal),
        )
    except data_lib.DataError:
        raise
    except ValueError as err:  # the simulation failed (systems.simulate): the config's system and x0
        raise config_lib.ConfigError(f"{err} (system={s.name}, system.x0={list(s.x0)})") from None


def simulated_system(cfg: config_lib.Config) -> systems_lib.ControlAffineSystem:
    """The config's system (`system.name`, `system.params`, `system._target_`); a bad one is a `ConfigError`."""
    try:
        return systems_lib.make_system(cfg.system.name, cfg.system.params, cfg.system._target_)
    except ValueError as err:
        raise config_lib.ConfigError(str(err)) from None


def data_shapes(cfg: config_lib.Config) -> data_lib.Dataset | None:
    """Zeros shaped like a simulated run's training data (its trajectories and early stopping's
    held-out ones): what its step compiles for. None for a data file."""
    s, d = cfg.system, cfg.data
    if s.name == "from_file":
        return None
    system = simulated_system(cfg)
    y, u = np.zeros((s.n_train, s.lift_dim)), np.zeros((s.n_train - 1, system.input_dim))
    return data_lib.Dataset(y_train=y, u_train=u, scaler=data_lib.Scaler(np.float64(-1.0), np.float64(2.0)),
                            state_basis=np.zeros((s.lift_dim, system.state_dim)), dt=s.dt, eval_y=None, eval_u=None,
                            info={}, extra_train=((y, u),) * (d.train_trajectories - 1),
                            stop_train=((y, u),) * int(cfg.train.early_stopping))


def compile_before_data(cfg: config_lib.Config, pool) -> chunks_lib.Ahead | None:
    """Start compiling a simulated run's first chunk from its config alone (`chunks.compile_before_data`),
    where its pieces fit nothing on the data (their spec does not depend on it); None otherwise."""
    shapes = data_shapes(cfg)
    if shapes is None or model_lib.fits_data(model_spec(cfg, shapes)):
        return None
    spec, start = fitted_model(cfg, shapes)
    run_plan = trainer_lib.plan(cfg, step_config(cfg, shapes, spec), fingerprint="")
    return chunks_lib.compile_before_data(cfg, shapes, run_plan, start, pool)


def file_evaluation(cfg: config_lib.Config) -> tuple[config_lib.Config, list[str]]:
    """A data file's run evaluates on something: a file without test arrays holds out its last
    episode (`data.split=validation`) where it has two or more, and a held-out episode shorter
    than `data.eval_steps` is evaluated whole. Returns the config (the changes are in it, so in
    the fingerprint) and a line saying each change, for the log once the run owns its folder.
    The file is read here and again by `build_dataset`: its arrays on the host twice for a moment."""
    d, notes = cfg.data, []
    if cfg.system.name != "from_file":
        return cfg, notes
    ep = episodes_lib.load_episodes(d.path, min_samples=max(cfg.model.k_m, cfg.model.k_tm) + 1)
    split, steps = d.split, d.eval_steps
    if split == Split.test and not ep.test and len(ep.ys) >= 2:
        notes.append(f"the data file has no test arrays: its last episode ({ep.names[-1]}) is held out to evaluate "
                     f"the model (data.split=validation)")
        split = Split.validation
    if split == Split.validation and len(ep.ys) >= 2 and ep.ys[-1].shape[0] < steps:
        length = ep.ys[-1].shape[0]
        notes.append(f"data.eval_steps={steps} is longer than the held-out episode ({ep.names[-1]}, {length} samples): "
                     f"it is evaluated whole (data.eval_steps={length})")
        steps = length
    if (split, steps) == (d.split, d.eval_steps):
        return cfg, notes
    return dataclasses.replace(cfg, data=dataclasses.replace(d, split=split, eval_steps=steps)), notes


def model_spec(cfg: config_lib.Config, dataset: data_lib.Dataset) -> model_lib.ModelSpec:
    """The spec of `cfg.model` on `dataset`'s dimensions (its pieces not yet fitted: `fitted_model`)."""
    return loading_lib.run_spec(cfg, obs_dim=dataset.obs_dim, input_dim=dataset.input_dim, dt=dataset.dt)


def fitted_model(cfg: config_lib.Config, dataset: data_lib.Dataset) -> tuple[model_lib.ModelSpec, train_lib.Start]:
    """The run's spec with its pieces fitted on the training data (a dictionary lift's
    cross-validated dictionary), and what their initialisation reads (`train.Start`)."""
    spec = model_spec(cfg, dataset)
    data = pieces.FitData(tuple(y for y, _ in dataset.train_trajectories), tuple(u for _, u in dataset.train_trajectories),
                          np.asarray(dataset.scaler.low), np.asarray(dataset.scaler.span))
    try:
        spec, fitted = model_lib.fit_pieces(spec, data)
    except ValueError as err:  # pieces that do not go together, or a fit the data cannot give
        raise config_lib.ConfigError(f"model: {err}") from None
    if not (spec.uses_data or spec.operator.refits):
        return spec, train_lib.Start(data=None, fitted=fitted)
    arrays = (tuple(jnp.asarray(y, jnp.float32) for y in data.scaled()), tuple(jnp.asarray(u, jnp.float32) for u in data.us))
    return spec, train_lib.Start(data=arrays, fitted=fitted)


def loss_weights(cfg: config_lib.Config, dataset: data_lib.Dataset) -> losses_lib.LossWeights:
    """The loss of `cfg.model` with its extra terms; the stability penalty checks inputs up to the
    data's largest |u|."""
    u_bound = max(float(np.max(np.abs(u))) for _, u in dataset.train_trajectories)
    try:
        terms = tuple((name, pieces.build(node, pieces.Term, f"model.terms.{name}", trusted=True))
                      for name, node in sorted(cfg.model.terms.items()))
    except pieces.PieceError as err:
        raise config_lib.ConfigError(str(err)) from None
    return config_lib.same_named(losses_lib.LossWeights, cfg.model, u_bound=u_bound, terms=terms)


def step_config(cfg: config_lib.Config, dataset: data_lib.Dataset,
                spec: model_lib.ModelSpec | None = None) -> train_lib.StepConfig:
    """The static step of `cfg` on `dataset`, with `spec` (default `model_spec`: its pieces unfitted)."""
    lengths = [y.shape[0] for y, _ in dataset.train_trajectories]
    n_train = min(lengths)
    where = "the data" if len(set(lengths)) == 1 else "the shortest training episode"
    config_lib.check_window(cfg, n_train, f"the {n_train} training samples of {where}")
    streaming.group_episodes(dataset.train_trajectories, cfg.train.batch_size, cfg.train.data_budget_mb)  # refuses
    blocks = sum(windows_lib.num_blocks(y.shape[0], cfg.train.batch_size) for y, _ in dataset.train_trajectories)
    try:
        method = pieces.build(cfg.train.optimizer, pieces.Optimizer, "train.optimizer", trusted=True)
    except pieces.PieceError as err:
        raise config_lib.ConfigError(str(err)) from None
    return config_lib.same_named(train_lib.StepConfig, cfg.train, spec=spec or model_spec(cfg, dataset),
                       weights=loss_weights(cfg, dataset), num_blocks=blocks, tc_start_epoch=cfg.model.tc_start_epoch,
                       decay_epochs=tuple(cfg.train.decay_epochs), method=method)


SIMULATOR_ONLY = ("num_samples", "x0", "u_max", "hold", "signal", "lift_dim")  # no data file has them


def config_text(cfg: config_lib.Config, dataset: data_lib.Dataset) -> str:
    """`config.yaml`: the config the run ran. A data file's run records the file's facts in
    `system` (its `dt`, episodes and channels) instead of the simulator's fields, which do not
    apply to it (results.json's `config`, what the fingerprint hashes, keeps every field)."""
    d = OmegaConf.to_container(OmegaConf.structured(cfg), enum_to_str=True)
    if cfg.system.name == "from_file":
        unset = () if cfg.system._target_ else ("_target_", "params")  # a file's run may name its plant for control
        d["system"] = {k: v for k, v in d["system"].items() if k not in SIMULATOR_ONLY + unset} | {
            "dt": dataset.dt, "episodes": dataset.info["episodes"], "obs_dim": dataset.obs_dim,
            "input_dim": dataset.input_dim}
    return OmegaConf.to_yaml(d)


def data_record(dataset: data_lib.Dataset) -> dict:
    """What `results.json` says of the data (and what `load_run` needs to rebuild the model)."""
    scaler = {"low": np.asarray(dataset.scaler.low).tolist(), "span": np.asarray(dataset.scaler.span).tolist()}
    return dataset.info | {"n_train": int(dataset.y_train.shape[0]), "obs_dim": dataset.obs_dim,
                           "input_dim": dataset.input_dim, "dt": dataset.dt, "scaler": scaler}


def evaluation(cfg: config_lib.Config, dataset: data_lib.Dataset, spec, state: train_lib.TrainState) -> dict:
    """The learned model's scores on the evaluation set, with the configured headline."""
    out = eval_lib.evaluate(spec, train_lib.model_params(state), dataset, state.diverged,
                            reencode_every=cfg.model.reencode_every)
    if cfg.model.ensemble != Ensemble.none:  # the configured headline: one ensemble prediction per IC
        out["headline"] = out["ensemble"][cfg.model.ensemble.value]["summary"]
    return out


def log_scores(cfg: config_lib.Config, dataset: data_lib.Dataset, results: dict) -> None:
    nan = lambda v: float("nan") if v is None else v
    summary = results["evaluation"].get("headline", results["evaluation"]["summary"])
    log.info("%s error over %d ICs x %d seeds: mean %.4g median %.4g", dataset.info["split"],
             dataset.eval_y.shape[0], cfg.train.seeds, nan(summary["mean"]), nan(summary["median"]))
    for name, peer in results["peers"].items():
        log.info("  peer %-21s mean %.4g median %.4g", name, nan(peer["summary"]["mean"]), nan(peer["summary"]["median"]))


RUN_FILES = (RESULTS, TIMING, CONFIG, trainer_lib.METRICS, trainer_lib.CHECKPOINTS, ckpt_lib.UNREADABLE)
LOGGER_OUTPUTS = {Logger.csv: loggers_lib.CSV_FILE, Logger.tensorboard: loggers_lib.TENSORBOARD_DIR,
                  Logger.wandb: loggers_lib.WANDB_DIR}
PRODUCED = (*RUN_FILES, *loggers_lib.OUTPUTS)  # every entry a run may write into its folder


def writes(cfg: config_lib.Config, own: tuple[str, ...] = ()) -> tuple[str, ...]:
    """The entries a run of `cfg` writes into its folder; `own`, its caller's (figures, Hydra's record)."""
    return (*RUN_FILES, *(LOGGER_OUTPUTS[name] for name in cfg.run.loggers if name in LOGGER_OUTPUTS), *own)


def folder_claim(cfg: config_lib.Config, out_dir: str, digest: str | None,
                 own: tuple[str, ...] = ()) -> claim_lib.Claim:
    """What a run of `cfg` (on data of `digest`) asks of `out_dir`; `own` as in `writes`."""
    return claim_lib.Claim(out_dir, writes=writes(cfg, own), may_write=(*PRODUCED, *own),
                            is_this_run=identity.accepts(cfg, digest),
                            is_project_record=identity.written_by_project, overwrite=cfg.run.overwrite)


def train_and_evaluate(cfg: config_lib.Config, out_dir: str, figures=None, started: float | None = None, *,
                       own: tuple[str, ...] = (), on_claim=None) -> dict:
    """Run one configuration into `out_dir` (holding its lock) and return (and write) its results.

    `figures(results, out_dir)`, if given, draws the run's figures before `results.json` is
    written; `started`, the `time.perf_counter()` at which the process began (imports, Hydra),
    makes `timing.json` count that start-up too. `own` names what the caller writes into the folder
    (its figures, Hydra's record and job log); `on_claim(out_dir)` runs once the folder is this
    run's, before the run's first write (experiments.run writes Hydra's record there). A refused
    run changes nothing in the folder.
    """
    cfg, notes = file_evaluation(config_lib.validate(config_lib.to_config(cfg)))
    folder_lib.prepare(out_dir)
    digest = identity.data_digest(cfg)
    claim = folder_claim(cfg, out_dir, digest, own)
    claim.check()  # and again under the lock: a folder refused outright does not even get a lock file
    with folder_lib.owned(out_dir), concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="before-data") as pool:
        return _train_and_evaluate(cfg, out_dir, digest, claim, figures, started, on_claim, notes, pool)


def _train_and_evaluate(cfg: config_lib.Config, out_dir: str, digest: str | None, claim: claim_lib.Claim, figures,
                        started: float | None, on_claim, notes: list[str], pool) -> dict:
    clock = trainer_lib.PhaseClock()
    if started is not None:
        clock.seconds["startup"] = time.perf_counter() - started
    fp = identity.fingerprint(cfg, digest)
    is_this_run = identity.accepts(cfg, digest)
    takeover = claim.check()
    if not cfg.run.overwrite:  # overwrite removes the checkpoints below
        trainer_lib.check_resumable(cfg, out_dir, is_this_run)
    before = compile_before_data(cfg, pool)
    with clock.phase("data"):
        dataset = build_dataset(cfg)
    if dataset.eval_y is not None:  # an undefined metric is refused before any training
        eval_lib.check_targets(dataset.eval_y, dataset.state_basis)
    spec, start = fitted_model(cfg, dataset)
    step_cfg = step_config(cfg, dataset, spec)
    takeover.apply()  # every refusal is behind: the folder is this run's
    if on_claim is not None:
        on_claim(out_dir)
    for note in notes:  # logged once the folder is this run's (its job log opens at the first line)
        log.info(note)
    atomic.write_atomic(os.path.join(out_dir, CONFIG), config_text(cfg, dataset))
    ckpts = ckpt_lib.Checkpoints(os.path.join(out_dir, trainer_lib.CHECKPOINTS))
    try:  # the last checkpoint is written while the run is evaluated, and on disk before its results
        state, train_info = trainer_lib.train(cfg, dataset, out_dir, ckpts, step_cfg, fp, clock, is_this_run, start,
                                              before)
        results = scored(cfg, dataset, step_cfg.spec, state, fp, digest, clock)
    finally:
        with clock.phase("checkpoint"):
            ckpts.close()
    failed = all_diverged(results, out_dir)
    if figures is not None and "evaluation" in results and failed is None:
        with clock.phase("figures"):
            figures(results, out_dir)
    atomic.write_json_atomic(os.path.join(out_dir, TIMING), clock.timing() | train_info
                             | {"backend": jax.default_backend()})
    atomic.write_json_atomic(os.path.join(out_dir, RESULTS), results)  # last: the run is complete
    loggers_lib.log_results(cfg.run.loggers, out_dir, results, results["config"], str(cfg.run.wandb_mode))
    if failed is not None:
        raise failed
    return results


def all_diverged(results: dict, out_dir: str) -> failures.RunFailed | None:
    """Where every seed diverged the run has no model to score: a `RunFailed` naming the seeds and
    what to try (raised once its files are written, for inspection); else None."""
    diverged = results["diverged"]
    if not diverged or len(diverged) < results["config"]["train"]["seeds"]:
        return None
    where = ", ".join(f"seed {d['seed']} at epoch {d['epoch']}" for d in diverged)
    return failures.RunFailed(f"every seed diverged in training ({where}): the run has no model to score; "
                              f"lower train.lr or train.grad_clip (its files are kept in {out_dir})")


def scored(cfg: config_lib.Config, dataset: data_lib.Dataset, spec, state: train_lib.TrainState, fp: str,
           digest: str | None, clock: trainer_lib.PhaseClock) -> dict:
    """The results of a trained state: what ran, on what data, and (with test arrays) its scores and the peers'."""
    diverged = [{"seed": s, "epoch": int(state.diverged_epoch[s])} for s in range(cfg.train.seeds) if state.diverged[s]]
    record = data_record(dataset) | ({} if digest is None else {"sha256": digest})
    results = {"config": config_lib.recorded(cfg), "fingerprint": fp, "data": record, "diverged": diverged,
               "model": model_lib.spec_record(spec)}
    if state.best is not None:  # early stopping: the epochs trained when each seed's kept parameters were reached
        results["early_stopping"] = {"epoch": [int(e) for e in state.best.epoch],
                                     "validation_error": [float(e) for e in state.best.error]}
    if dataset.eval_y is None:
        log.info("the data file has no test arrays and one episode: no evaluation (give it test_y0, test_u and "
                 "test_y, or two or more episodes)")
        return results
    with clock.phase("eval"):
        results["evaluation"] = evaluation(cfg, dataset, spec, state)
    with clock.phase("peers"):
        results["peers"] = eval_lib.evaluate_peers(dataset, cfg.peers)
    log_scores(cfg, dataset, results)
    return results


def recorded_config(results: dict, allowed_targets=()) -> config_lib.Config:
    """The config a run folder records, read as untrusted input (`config.from_record`): a
    `system._target_` it names is refused (it would import and run that code) unless listed in
    `allowed_targets`, and its `system.params` must be plain values."""
    cfg = config_lib.from_record(results["config"])
    try:
        systems_lib.check_plain(cfg.system.params)
    except ValueError as err:
        raise config_lib.ConfigError(f"the run's recorded {err}") from None
    target = cfg.system._target_
    if target is not None and target not in allowed_targets:
        raise config_lib.ConfigError(f"the run names system._target_={target!r}, code this command will not import; "
                                     f"allow it explicitly if you trust it (allow_target=[{target}])")
    return cfg


def rebuild_dataset(results: dict, split: str | None = None, allowed_targets=()) -> data_lib.Dataset:
    """A finished run's dataset again (for `split`), refusing a data file changed since it ran."""
    cfg = recorded_config(results, allowed_targets)
    if results["data"].get("sha256") != identity.data_digest(cfg):
        raise config_lib.ConfigError(f"data.path={cfg.data.path!r} has changed since the run read it (SHA-256 differs)")
    return build_dataset(cfg, split)


