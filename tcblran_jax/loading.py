"""Loading a finished run as a `LearnedModel`: its `results.json` and the parameters-only item of
its latest checkpoint (no optimiser state, and no training code imported)."""

from __future__ import annotations

import functools
import json
import numbers
import os

import jax
import jax.numpy as jnp
import numpy as np

from tcblran_jax import checkpoint as ckpt_lib
from tcblran_jax import config as config_lib
from tcblran_jax import limits
from tcblran_jax import model as model_lib
from tcblran_jax import pieces
from tcblran_jax.config import ConfigError
from tcblran_jax.data import DataError, Scaler
from tcblran_jax.learned import LearnedModel

RESULTS = "results.json"


def check_spec(spec: model_lib.ModelSpec, num_seeds, label: str = "model") -> None:
    """Refuse (a `DataError` naming `label`) a spec beyond `limits`' caps, or `num_seeds` stacked
    seeds of it that cannot fit the memory budget, before anything is traced or allocated for it."""
    error = lambda message: DataError(f"{label}: {message}")  # noqa: E731
    if not _is_int(num_seeds) or num_seeds < 1:
        raise error(f"num_seeds={num_seeds!r} must be an int >= 1")
    limits.check_cap("depth", spec.depth, limits.MAX_DEPTH, "hidden layers", error)
    limits.check_cap("latent_dim", spec.latent_dim, limits.MAX_LATENT_DIM, "latent states", error)
    params = limits.model_params(spec.obs_dim, spec.input_dim, spec.latent_dim, spec.hidden, spec.depth)
    part = limits.Part(f"{num_seeds} seeds of {params} parameters (obs_dim={spec.obs_dim}, hidden={spec.hidden}, "
                       f"depth={spec.depth}, latent_dim={spec.latent_dim})", limits.loaded_model_bytes(params, num_seeds),
                       "no trained model of that size loads here: is the file what it claims to be?")
    limits.check_memory([part], "loading this model", error)


def _is_int(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def abstract_params(spec: model_lib.ModelSpec, num_seeds: int):
    """Zeros in the shapes of `num_seeds` stacked float32 params (from `jax.eval_shape`: nothing
    computed), once `check_spec` has let them through."""
    check_spec(spec, num_seeds)
    init = jax.vmap(functools.partial(model_lib.init_params, spec))
    shapes = jax.eval_shape(lambda: init(jax.random.split(jax.random.key(0), num_seeds)))
    return jax.tree.map(lambda s: np.zeros(s.shape, np.float32), shapes)


def path_name(path) -> str:
    return "/".join(str(getattr(k, "key", k)) for k in path)


def check_params(spec: model_lib.ModelSpec, params, num_seeds: int, label: str = "model") -> None:
    """Refuse params whose structure or shapes differ from `num_seeds` stacked seeds of `spec`, or
    that are not finite floating-point weights (a diverged seed keeps its last finite ones)."""
    like = abstract_params(spec, num_seeds)
    want = jax.tree_util.tree_flatten_with_path(like)[0]
    if jax.tree.structure(params) != jax.tree.structure(like):
        raise DataError(f"{label}: params: expected the arrays {[path_name(p) for p, _ in want]}")
    for (path, ref), x in zip(want, jax.tree.leaves(params)):
        name, x = f"{label}: params {path_name(path)}", np.asarray(x)
        if x.shape != ref.shape:
            raise DataError(f"{name}: shape {x.shape}, expected {ref.shape}")
        if not jnp.issubdtype(x.dtype, jnp.floating):
            raise DataError(f"{name}: dtype {x.dtype}, expected floating-point weights")
        bad = int(x.size - np.count_nonzero(np.isfinite(x)))
        if bad:
            raise DataError(f"{name}: {bad} NaN or Inf weight(s); a trained model's weights are finite")


def from_parts(spec: model_lib.ModelSpec, params, scaler: Scaler, diverged=None, *, system: str = "",
               config: dict | None = None, label: str = "model") -> LearnedModel:
    """A checked model from its pieces: `params` stacked per seed, `diverged` a bool per seed
    (default none), `config` the recorded config (its `model.reencode_every` is honoured); `label`
    names their source in a refusal (a `DataError`)."""
    num_seeds = _seed_count(params, label)
    check_params(spec, params, num_seeds, label)
    config = _config_record(config, label)
    if not isinstance(system, str):
        raise DataError(f"{label}: system={system!r} must be a string")
    return LearnedModel(spec=spec, params=params, low=_scaler_array(scaler.low, "low", spec.obs_dim, label),
                        span=_scaler_array(scaler.span, "span", spec.obs_dim, label),
                        diverged=_diverged_flags(diverged, num_seeds, label), system=system,
                        reencode_every=checked_reencode((config.get("model") or {}).get("reencode_every"),
                                                        f"{label}: config model.reencode_every"),
                        config_json=json.dumps(config, sort_keys=True))


def _seed_count(params, label: str) -> int:
    """The length S of the seed axis of `params["A"] (S, N_l, N_l)`, at least 1."""
    try:
        shape = np.shape(params["A"]) if isinstance(params, dict) and "A" in params else ()
    except ValueError:  # a ragged nesting
        shape = ()
    if len(shape) != 3 or shape[0] < 1:
        raise DataError(f"{label}: params: expected 'A' (S, N_l, N_l) with S >= 1 seeds, got shape {shape}")
    return int(shape[0])


def _config_record(config, label: str) -> dict:
    """The recorded config (`{}` for None): a mapping, its `model` entry one too (or absent)."""
    config = {} if config is None else config
    model = config.get("model") if isinstance(config, dict) else None
    if not isinstance(config, dict) or not isinstance(model, dict | None):
        raise DataError(f"{label}: config: expected a mapping whose model entry is a mapping")
    return config


def checked_reencode(value, name: str) -> int | None:
    """`model.reencode_every` as read: None (never) or an int >= 1; else a `DataError` naming `name`."""
    if value is None or (_is_int(value) and value >= 1):
        return None if value is None else int(value)
    raise DataError(f"{name}={value!r} must be an int >= 1 or null (never)")


def _scaler_array(value, name: str, obs_dim: int, label: str) -> np.ndarray:
    """A scaler's `low` or `span` as float64: numbers, scalar or one per channel, finite (a span > 0)."""
    where = f"{label}: scaler {name}"
    try:
        a = np.asarray(value)
    except ValueError:  # a ragged nesting
        raise DataError(f"{where}: not an array of numbers") from None
    if a.dtype.kind not in "iuf":
        raise DataError(f"{where}: expected numbers, got {a.dtype}")
    if a.shape not in ((), (obs_dim,)):
        raise DataError(f"{where}: shape {a.shape}, expected () or ({obs_dim},) for {obs_dim} channels")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise DataError(f"{where}: contains NaN or Inf")
    if name == "span" and np.any(a <= 0):
        raise DataError(f"{where}: {int(np.sum(a <= 0))} value(s) <= 0; the min-max range of training data is > 0")
    return a


def _diverged_flags(diverged, num_seeds: int, label: str) -> tuple[bool, ...]:
    """One bool per seed (None: no seed diverged)."""
    if diverged is None:
        return (False,) * num_seeds
    try:
        flags = np.asarray(diverged)
    except ValueError:
        flags = np.asarray(None)
    if flags.dtype != bool or flags.ndim != 1:
        raise DataError(f"{label}: diverged: expected {num_seeds} bools (one per seed), got {flags.dtype} "
                        f"of shape {flags.shape}")
    if flags.size != num_seeds:
        raise DataError(f"{label}: diverged: {flags.size} flags for {num_seeds} seeds")
    return tuple(bool(d) for d in flags)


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


def run_spec(cfg: config_lib.Config, *, obs_dim: int, input_dim: int, dt: float,
             trusted: bool | tuple = True) -> model_lib.ModelSpec:
    """The model spec of a run: `cfg.model`'s fields and pieces with the data's dimensions and dt.

    `trusted` as in `pieces.build`: True for a user's own config; for a recorded one, the targets
    besides this package's pieces that it may name.
    """
    try:
        built = {name: pieces.build(getattr(cfg.model, name), kind, f"model.{name}", trusted)
                 for name, kind in model_lib.PIECES.items()}
    except pieces.PieceError as err:
        raise ConfigError(str(err)) from None
    return config_lib.same_named(model_lib.ModelSpec, cfg.model, obs_dim=obs_dim, input_dim=input_dim, dt=dt, **built)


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


def from_run(run_dir: str, results: dict, allowed_targets=()) -> LearnedModel:
    """The model of the run in `run_dir` whose `results.json` is `results` (see `load_run`)."""
    cfg = config_lib.from_record(results["config"])  # builds no system: imports nothing it names
    where = os.path.join(run_dir, RESULTS)
    try:
        data, seeds = results["data"], cfg.train.seeds
        spec = recorded_spec(results, cfg, tuple(allowed_targets))
        scaler = Scaler(data["scaler"]["low"], data["scaler"]["span"])
        diverged = results["diverged"]
    except KeyError as err:
        raise ConfigError(f"{where} is not a readable results file (no {err})") from None
    except pieces.PieceError as err:
        raise ConfigError(f"{where}: {err}") from None
    except (TypeError, ValueError) as err:  # ModelSpec names a field of the wrong type or range
        raise ConfigError(f"{where} is not a readable results file ({err})") from None
    check_spec(spec, seeds, where)  # before the checkpoint's shapes are traced
    gone = _diverged_seeds(diverged, seeds, where)
    params = restore_params(run_dir, spec, seeds)
    return from_parts(spec, params, scaler, [s in gone for s in range(seeds)], system=data.get("system", ""),
                      config=results["config"], label=where)


def recorded_spec(results: dict, cfg: config_lib.Config, allowed_targets: tuple) -> model_lib.ModelSpec:
    """A run's spec: its `model` record (the pieces as fitted on its data), or for a run from before
    the record, its config's on its data's dimensions; pieces beyond this package's only if allowed."""
    data = results["data"]
    if "model" in results:
        spec = model_lib.spec_from_record(results["model"], trusted=allowed_targets)
        for name in ("obs_dim", "input_dim", "dt"):
            if data[name] != getattr(spec, name):
                raise ValueError(f"its data record's {name}={data[name]!r} differs from its model record's "
                                 f"{getattr(spec, name)!r}")
        return spec
    return run_spec(cfg, obs_dim=data["obs_dim"], input_dim=data["input_dim"], dt=data["dt"], trusted=allowed_targets)


def _diverged_seeds(entries, seeds: int, where: str) -> set[int]:
    """The seeds `results.json`'s `diverged` list names (`{"seed": s, "epoch": e}` each), each once."""
    if not isinstance(entries, list):
        raise ConfigError(f"{where}: diverged: expected a list of {{'seed': S, 'epoch': E}}, got {type(entries).__name__}")
    gone = set()
    for entry in entries:
        seed = entry.get("seed") if isinstance(entry, dict) else None
        if not (_is_int(seed) and 0 <= seed < seeds) or seed in gone:
            raise ConfigError(f"{where}: diverged: {str(entry)[:80]!r} does not name one of the seeds 0..{seeds - 1} "
                              f"once")
        gone.add(int(seed))
    return gone


def load_run(run_dir: str, allowed_targets=()) -> LearnedModel:
    """A finished run's model: `results.json` and the latest checkpoint's parameters (no optimiser
    state). A piece the run names beyond this package's is built only if `allowed_targets` lists it."""
    return from_run(run_dir, read_results(run_dir), allowed_targets)
