"""One experiment, end to end: data -> training (with checkpoints) -> evaluation -> results.json."""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from omegaconf import OmegaConf

from tcblran_jax import checkpoint as ckpt_lib
from tcblran_jax import config as config_lib
from tcblran_jax import data as data_lib
from tcblran_jax import evaluate as eval_lib
from tcblran_jax import losses as losses_lib
from tcblran_jax import model as model_lib
from tcblran_jax import systems as systems_lib
from tcblran_jax import train as train_lib

log = logging.getLogger("tcblran_jax")
logging.getLogger("absl").setLevel(logging.WARNING)  # orbax logs every save at INFO

RESULTS = "results.json"
METRICS = "metrics.jsonl"
TIMING = "timing.json"


def build_dataset(cfg: config_lib.Config, split: str | None = None) -> data_lib.Dataset:
    """The dataset of a config (data seed `data.seed`), for `split` (default `data.split`)."""
    s, d = cfg.system, cfg.data
    key = jax.random.key(d.seed)
    if s.name == "from_file":
        return data_lib.file_dataset(
            d.path, key=key, n_train=s.n_train, snr_db=cfg.noise.snr_db,
            per_channel_scaling=d.per_channel_scaling, min_samples=max(cfg.model.k_m, cfg.model.k_tm) + 1,
        )
    system = systems_lib.make_system(s.name, s.params, s._target_)
    if len(s.x0) != system.state_dim:
        raise config_lib.ConfigError(f"system.x0 has {len(s.x0)} entries, system {system.name!r} has {system.state_dim} states")
    return data_lib.simulated_dataset(
        system, key=key, dt=s.dt, num_samples=s.num_samples, x0=s.x0, u_max=s.u_max, hold=s.hold,
        n_train=s.n_train, lift_dim=s.lift_dim, snr_db=cfg.noise.snr_db,
        per_channel_scaling=d.per_channel_scaling, num_eval=d.num_eval, eval_steps=d.eval_steps,
        eval_ics=d.eval_ics, split=split or d.split, train_trajectories=d.train_trajectories,
    )


def model_spec(cfg: config_lib.Config, dataset: data_lib.Dataset) -> model_lib.ModelSpec:
    m = cfg.model
    return model_lib.ModelSpec(
        obs_dim=dataset.obs_dim, input_dim=dataset.input_dim, latent_dim=m.latent_dim, hidden=m.hidden,
        depth=m.depth, discretization=m.discretization, dt=dataset.dt, a_scale=m.a_scale, b_init_std=m.b_init_std,
    )


def step_config(cfg: config_lib.Config, dataset: data_lib.Dataset) -> train_lib.StepConfig:
    m, t = cfg.model, cfg.train
    n_train = dataset.y_train.shape[0]
    config_lib.check_window(cfg, n_train, f"the {n_train} training samples of the data")
    return train_lib.StepConfig(
        spec=model_spec(cfg, dataset),
        weights=losses_lib.LossWeights(m.k_m, m.k_tm, m.gamma_id, m.gamma_fwd, m.gamma_tc, m.gamma_stab,
                                       m.stab_radius, max(float(np.max(np.abs(u))) for _, u in dataset.train_trajectories)),
        batch_size=t.batch_size,
        num_blocks=len(dataset.train_trajectories) * data_lib.num_blocks(n_train, t.batch_size),
        tc_start_epoch=m.tc_start_epoch, lr=t.lr, lr_decay=t.lr_decay, decay_epochs=tuple(t.decay_epochs),
        weight_decay=t.weight_decay, grad_clip=t.grad_clip,
    )


def config_dict(cfg: config_lib.Config) -> dict:
    """The config as recorded with results: without how this process was invoked (resume, paths)."""
    d = OmegaConf.to_container(OmegaConf.structured(cfg), resolve=True)
    d["train"].pop("resume"), d.pop("out_dir"), d.pop("debug")
    return d


def fingerprint(cfg: config_lib.Config) -> str:
    """A hash of everything that changes the numbers (not logging, checkpoint or device layout)."""
    d = config_dict(cfg)
    for key in ("log_every", "checkpoint_every", "devices", "batching"):
        d["train"].pop(key)
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def _recorded_config(meta: dict, out_dir: str) -> dict | None:
    """The config a checkpoint was trained with: its metadata, or the run's `results.json`."""
    if "config" in meta:
        return meta["config"]
    return ckpt_lib.read_json(os.path.join(out_dir, RESULTS)).get("config")


def _trained_as(cfg: config_lib.Config, recorded: dict | None) -> bool:
    """Whether a recorded config is `cfg`, reading options it lacks (added since) at their defaults."""
    if recorded is None:
        return False
    try:
        return fingerprint(config_lib.to_config(recorded)) == fingerprint(cfg)
    except config_lib.ConfigError:  # a key that no longer exists
        return False


def _read_metrics(path: str, before_epoch: int) -> list[str]:
    """Lines of an existing metrics file for epochs before `before_epoch` (a torn last line is dropped)."""
    if not os.path.exists(path):
        return []
    lines = []
    with open(path) as f:
        for line in f:
            try:
                if json.loads(line)["epoch"] < before_epoch:
                    lines.append(line.rstrip("\n"))
            except (json.JSONDecodeError, KeyError):
                continue
    return lines


def _metric_lines(metrics: dict, first_epoch: int, lr_of_epoch) -> list[str]:
    host = {k: np.asarray(v) for k, v in metrics.items()}  # (S, E)
    lines = []
    for e in range(next(iter(host.values())).shape[1]):
        epoch = first_epoch + e
        row = {"epoch": epoch, "lr": lr_of_epoch(epoch)}
        row.update({k: [None if not math.isfinite(x) else float(x) for x in v[:, e]] for k, v in host.items()})
        lines.append(json.dumps(row))
    return lines


def num_epochs(cfg: config_lib.Config, steps_per_epoch: int) -> int:
    """Training length in epochs: `train.epochs`, or `train.steps` optimiser steps rounded up to epochs."""
    if cfg.train.steps is None:
        return cfg.train.epochs
    return -(-cfg.train.steps // steps_per_epoch)


def _restore_latest_readable(ckpts: ckpt_lib.Checkpoints, like, out_dir: str):
    """The newest checkpoint that restores; a damaged one is skipped with a warning."""
    for epoch in sorted(ckpts.all_epochs(), reverse=True):
        try:
            state, meta = ckpts.restore(epoch, like)
            if int(meta["epoch"]) != epoch:
                raise ValueError(f"its metadata says epoch {meta['epoch']}")
            return state, meta
        except Exception as err:  # truncated or corrupted files
            moved = ckpts.set_aside(epoch)
            log.warning("checkpoint %d is unreadable (%s); moved to %s, trying an older one", epoch,
                        (str(err).splitlines() or [type(err).__name__])[0][:200], moved)
    raise config_lib.ConfigError(f"no readable checkpoint in {out_dir}/checkpoints; remove it to start afresh")


def train(cfg: config_lib.Config, dataset: data_lib.Dataset, out_dir: str):
    """Train `train.seeds` models in one vmapped program; checkpoint, log, and resume.

    Returns the stacked final state (host arrays) and a timing dict.
    """
    t_cfg = cfg.train
    step_cfg = step_config(cfg, dataset)
    horizon = step_cfg.weights.horizon
    windows = train_lib.windows_to_device(data_lib.dataset_windows(dataset, horizon, t_cfg.batch_size), horizon)
    max_devices = t_cfg.devices
    if step_cfg.spec.discretization == "expm" and jax.default_backend() == "cpu":
        max_devices = 1  # batched LAPACK calls (expm's solve) hung when two host devices ran them at once
    mesh = train_lib.seed_mesh(t_cfg.seeds, max_devices)
    windows = train_lib.replicate(windows, mesh)
    init_keys, shuffle_keys = train_lib.seed_keys(t_cfg.seed, t_cfg.seeds)
    t_init = time.perf_counter()
    state = jax.block_until_ready(train_lib.init_seeds(init_keys, shuffle_keys, cfg=step_cfg))
    t_init = time.perf_counter() - t_init

    ckpts = ckpt_lib.Checkpoints(os.path.join(out_dir, "checkpoints"))
    metrics_path = os.path.join(out_dir, METRICS)
    fp = fingerprint(cfg)
    start = 0
    latest = ckpts.latest_epoch()
    if latest is not None and not t_cfg.resume:
        raise config_lib.ConfigError(f"{out_dir} already holds checkpoints; pass train.resume=true to continue it")
    if latest is not None:
        host_state, meta = _restore_latest_readable(ckpts, jax.tree.map(np.asarray, state), out_dir)
        if meta.get("fingerprint") != fp and not _trained_as(cfg, _recorded_config(meta, out_dir)):
            raise config_lib.ConfigError(f"train.resume=true but {out_dir} was trained with a different config")
        state = jax.tree.map(jnp.asarray, host_state)
        start = int(meta["epoch"])
        log.info("resumed from the checkpoint at epoch %d", start)
    lines = _read_metrics(metrics_path, start)
    state = train_lib.shard_seeds(state, mesh)

    steps_per_epoch = step_cfg.num_blocks
    schedule = lambda e: float(step_cfg.lr * step_cfg.lr_decay ** sum(e >= d for d in step_cfg.decay_epochs if d > 0))
    timing = {"init_s": t_init, "compile_s": 0.0, "train_s": 0.0, "devices": int(mesh.size),
              "steps_per_epoch": steps_per_epoch}
    if latest is not None:  # the seconds that trained the checkpoint count too: a resume keeps them
        timing |= _trained_seconds(meta, out_dir) | {"resumed_at_epoch": start}
    epochs = num_epochs(cfg, steps_per_epoch)
    batching = t_cfg.batching or train_lib.default_batching(step_cfg)
    compiled = {}  # chunk length -> executable: one compile per length (at most two per run)
    key, hyper = train_lib.compile_key(step_cfg), train_lib.hyperparameters(step_cfg)
    epoch = start
    while epoch < epochs:
        n = min(t_cfg.log_every, epochs - epoch)
        t0 = time.perf_counter()
        if n not in compiled:
            compiled[n] = train_lib.run_chunk.lower(
                state, windows, jnp.int32(epoch), hyper, cfg=key, num_epochs=n, mesh=mesh, batching=batching).compile()
        t1 = time.perf_counter()
        state, metrics = compiled[n](state, windows, jnp.int32(epoch), hyper)
        jax.block_until_ready(state)
        t2 = time.perf_counter()
        timing["compile_s"] += t1 - t0
        timing["train_s"] += t2 - t1
        lines += _metric_lines(metrics, epoch, schedule)
        epoch += n
        ckpt_lib.write_atomic(metrics_path, "\n".join(lines) + "\n")
        if epoch % t_cfg.checkpoint_every == 0 or epoch == epochs:
            ckpts.save(epoch, state, {"epoch": epoch, "fingerprint": fp, "config": config_dict(cfg),
                                      "compile_s": timing["compile_s"], "train_s": timing["train_s"]})
        loss = np.asarray(metrics["loss"][:, -1])
        diverged = np.asarray(state["diverged"])
        log.info(
            "epoch %4d/%d  loss median %.4g [%.4g, %.4g]  id %.3g fwd %.3g tc %.3g  %.0f steps/s  diverged %d",
            epoch, epochs, np.nanmedian(loss), np.nanmin(loss), np.nanmax(loss),
            *(float(np.nanmedian(np.asarray(metrics[k][:, -1]))) for k in ("loss/id", "loss/fwd", "loss/tc")),
            n * steps_per_epoch / max(t2 - t1, 1e-9), int(diverged.sum()),
        )
    ckpts.close()
    return jax.tree.map(np.asarray, state), timing


def _trained_seconds(meta: dict, out_dir: str) -> dict:
    """Compile and train seconds up to a checkpoint: from its metadata, or (checkpoints written
    before they held them) from the `timing.json` of the session that wrote the run."""
    source = meta if "train_s" in meta else ckpt_lib.read_json(os.path.join(out_dir, TIMING))
    keys = ("compile_s", "train_s")
    return {k: float(source[k]) for k in keys} if all(k in source for k in keys) else {}


def train_and_evaluate(cfg: config_lib.Config, out_dir: str) -> dict:
    """Run one configuration into `out_dir` and return (and write) its results.

    `results.json` holds only what the computation determines (bit-identical across a resume);
    wall times go to `timing.json`.
    """
    cfg = config_lib.validate(config_lib.to_config(cfg))
    os.makedirs(out_dir, exist_ok=True)
    ckpt_lib.write_atomic(os.path.join(out_dir, "config.yaml"), OmegaConf.to_yaml(OmegaConf.structured(cfg)))
    t0 = time.perf_counter()
    dataset = build_dataset(cfg)
    timing = {"data_s": time.perf_counter() - t0, "backend": jax.default_backend()}
    state, train_timing = train(cfg, dataset, out_dir)
    timing |= train_timing
    spec = model_spec(cfg, dataset)
    results = {
        "config": config_dict(cfg),
        "fingerprint": fingerprint(cfg),
        "data": dataset.info | {
            "n_train": int(dataset.y_train.shape[0]), "obs_dim": dataset.obs_dim, "input_dim": dataset.input_dim,
            "dt": dataset.dt, "scaler": {"low": np.asarray(dataset.scaler.low).tolist(),
                                         "span": np.asarray(dataset.scaler.span).tolist()},
        },
        "diverged": [
            {"seed": s, "epoch": int(state["diverged_epoch"][s])}
            for s in range(cfg.train.seeds) if state["diverged"][s]
        ],
    }
    if dataset.eval_y is not None:
        t1 = time.perf_counter()
        results["evaluation"] = eval_lib.evaluate(spec, state["params"], dataset, state["diverged"],
                                                  reencode_every=cfg.model.reencode_every)
        if cfg.model.ensemble != "none":  # the configured headline: one ensemble prediction per IC
            results["evaluation"]["headline"] = results["evaluation"]["ensemble"][cfg.model.ensemble]["summary"]
        timing["eval_s"] = time.perf_counter() - t1
        t2 = time.perf_counter()
        results["peers"] = eval_lib.evaluate_peers(dataset, cfg.peers)
        timing["peers_s"] = time.perf_counter() - t2
        from tcblran_jax import plots

        plots.error_vs_time({cfg.model.name: results["evaluation"]["error_vs_time"]}, dataset.dt,
                            os.path.join(out_dir, "error_vs_time"), title=f"{dataset.info['system']}: error vs time")
        summary = results["evaluation"].get("headline", results["evaluation"]["summary"])
        log.info("%s error over %d ICs x %d seeds: mean %.4g median %.4g", dataset.info["split"],
                 dataset.eval_y.shape[0], cfg.train.seeds, summary["mean"] or float("nan"), summary["median"] or float("nan"))
        for name, peer in results["peers"].items():
            log.info("  peer %-21s mean %.4g median %.4g", name, peer["summary"]["mean"] or float("nan"),
                     peer["summary"]["median"] or float("nan"))
    else:
        log.info("the data file has no test arrays: no evaluation")
    ckpt_lib.write_json_atomic(os.path.join(out_dir, TIMING), timing)
    ckpt_lib.write_json_atomic(os.path.join(out_dir, RESULTS), results)
    return results


def load_run(run_dir: str):
    """A finished run's `(spec, stacked params, scaler, results)` from its results and last checkpoint."""
    path = os.path.join(run_dir, RESULTS)
    if not os.path.isfile(path):
        raise config_lib.ConfigError(f"run_dir={run_dir!r} holds no {RESULTS}: is it a finished run?")
    with open(path) as f:
        results = json.load(f)
    cfg = config_lib.to_config(results["config"])
    info = results["data"]
    shapes = data_lib.Dataset(  # only the shapes and dt matter for the model spec
        y_train=np.zeros((info["n_train"], info["obs_dim"])), u_train=np.zeros((info["n_train"] - 1, info["input_dim"])),
        scaler=data_lib.Scaler(np.asarray(info["scaler"]["low"]), np.asarray(info["scaler"]["span"])),
        state_basis=np.eye(info["obs_dim"]), dt=info["dt"], eval_y=None, eval_u=None, info=info,
    )
    step_cfg = step_config(cfg, shapes)
    like = train_lib.init_seeds(*train_lib.seed_keys(cfg.train.seed, cfg.train.seeds), cfg=step_cfg)
    ckpts = ckpt_lib.Checkpoints(os.path.join(run_dir, "checkpoints"))
    epoch = ckpts.latest_epoch()
    if epoch is None:
        raise config_lib.ConfigError(f"run_dir={run_dir!r} has no checkpoint")
    state, _ = ckpts.restore(epoch, jax.tree.map(np.asarray, like))
    ckpts.close()
    return step_cfg.spec, state["params"], shapes.scaler, results
