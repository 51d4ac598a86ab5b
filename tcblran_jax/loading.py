"""Loading a finished run as a `LearnedModel`: its `results.json` and the parameters-only item of
its latest checkpoint (no optimiser state, and no training code imported)."""

from __future__ import annotations

import functools
import json
import os

import jax
import numpy as np

from tcblran_jax import checkpoint as ckpt_lib
from tcblran_jax import config as config_lib
from tcblran_jax import model as model_lib
from tcblran_jax.config import ConfigError
from tcblran_jax.data import DataError, Scaler
from tcblran_jax.learned import LearnedModel

RESULTS = "results.json"


def abstract_params(spec: model_lib.ModelSpec, num_seeds: int):
    """Zeros in the shapes of `num_seeds` stacked float32 params (from `jax.eval_shape`: nothing computed)."""
    init = jax.vmap(functools.partial(model_lib.init_params, spec))
    shapes = jax.eval_shape(lambda: init(jax.random.split(jax.random.key(0), num_seeds)))
    return jax.tree.map(lambda s: np.zeros(s.shape, np.float32), shapes)


def path_name(path) -> str:
    return "/".join(str(getattr(k, "key", k)) for k in path)


def check_params(spec: model_lib.ModelSpec, params, num_seeds: int) -> None:
    """Refuse params whose structure or shapes differ from `num_seeds` stacked seeds of `spec`."""
    like = abstract_params(spec, num_seeds)
    want = jax.tree_util.tree_flatten_with_path(like)[0]
    if jax.tree.structure(params) != jax.tree.structure(like):
        raise DataError(f"params: expected the arrays {[path_name(p) for p, _ in want]}")
    for (path, ref), x in zip(want, jax.tree.leaves(params)):
        if np.shape(x) != ref.shape:
            raise DataError(f"params {path_name(path)}: shape {np.shape(x)}, expected {ref.shape}")


def from_parts(spec: model_lib.ModelSpec, params, scaler: Scaler, diverged=None, *, system: str = "",
               config: dict | None = None) -> LearnedModel:
    """A checked model from its pieces: `params` stacked per seed, `diverged` a bool per seed
    (default none), `config` the recorded config (its `model.reencode_every` is honoured)."""
    num_seeds = int(np.shape(params["A"])[0]) if isinstance(params, dict) and "A" in params else 0
    check_params(spec, params, num_seeds)
    diverged = (False,) * num_seeds if diverged is None else tuple(bool(d) for d in np.asarray(diverged).ravel())
    if len(diverged) != num_seeds:
        raise DataError(f"diverged: {len(diverged)} flags for {num_seeds} seeds")
    config = {} if config is None else config
    reencode = (config.get("model") or {}).get("reencode_every")
    return LearnedModel(spec=spec, params=params, low=np.asarray(scaler.low, np.float64),
                        span=np.asarray(scaler.span, np.float64), diverged=diverged, system=str(system),
                        reencode_every=None if reencode is None else int(reencode),
                        config_json=json.dumps(config, sort_keys=True))


def read_results(run_dir: str) -> dict:
    """The `results.json` of a finished run; a folder without one, or a torn one, is a `ConfigError`."""
    path = os.path.join(run_dir, RESULTS)
    if not os.path.isfile(path):
        raise ConfigError(f"run_dir={run_dir!r} holds no {RESULTS}: is it a finished run?")
    try:
        with open(path) as f:
            results = json.load(f)
        results["config"], results["data"]
    except (OSError, ValueError, KeyError, TypeError):
        raise ConfigError(f"{path} is not a readable results file") from None
    return results


def run_spec(cfg: config_lib.Config, *, obs_dim: int, input_dim: int, dt: float) -> model_lib.ModelSpec:
    """The model spec of a run: `cfg.model`'s fields with the data's dimensions and dt."""
    return config_lib.same_named(model_lib.ModelSpec, cfg.model, obs_dim=obs_dim, input_dim=input_dim, dt=dt)


def restore_params(run_dir: str, spec: model_lib.ModelSpec, num_seeds: int):
    """The stacked params of a run's latest checkpoint, from its parameters-only item."""
    folder = os.path.join(run_dir, ckpt_lib.CHECKPOINTS)
    if not os.path.isdir(folder):  # checked first: opening a checkpoint manager would create it
        raise ConfigError(f"run_dir={run_dir!r} has no checkpoint")
    ckpts = ckpt_lib.Checkpoints(folder, read_only=True)
    try:
        epoch = ckpts.latest_epoch()
        if epoch is None:
            raise ConfigError(f"run_dir={run_dir!r} has no checkpoint")
        try:
            return ckpts.restore_params(epoch, abstract_params(spec, num_seeds))
        except Exception as err:  # orbax raises many kinds: missing item, torn or corrupted files
            why = (str(err).splitlines() or [type(err).__name__])[0][:200]
            raise ConfigError(f"run_dir={run_dir!r}: the parameters of checkpoint {epoch} are unreadable "
                              f"({why})") from None
    finally:
        ckpts.close()


def from_run(run_dir: str, results: dict) -> LearnedModel:
    """The model of the run in `run_dir` whose `results.json` is `results` (see `load_run`)."""
    cfg = config_lib.to_config(results["config"])  # builds no system: imports nothing it names
    try:
        data, seeds = results["data"], cfg.train.seeds
        spec = run_spec(cfg, obs_dim=int(data["obs_dim"]), input_dim=int(data["input_dim"]), dt=data["dt"])
        scaler = Scaler(np.asarray(data["scaler"]["low"]), np.asarray(data["scaler"]["span"]))
        gone = {int(d["seed"]) for d in results["diverged"]}
    except (KeyError, TypeError, ValueError):
        raise ConfigError(f"{os.path.join(run_dir, RESULTS)} is not a readable results file") from None
    params = restore_params(run_dir, spec, seeds)
    return from_parts(spec, params, scaler, [s in gone for s in range(seeds)], system=data.get("system", ""),
                      config=results["config"])


def load_run(run_dir: str) -> LearnedModel:
    """A finished run's model: `results.json` and the latest checkpoint's parameters (no optimiser state)."""
    return from_run(run_dir, read_results(run_dir))
