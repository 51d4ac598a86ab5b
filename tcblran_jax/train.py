"""Training: AdamW with clipping and the step schedule, one jitted step vmapped over seeds.

Many epochs run inside one compiled `lax.scan` between checkpoints, so the host only touches
the device once per chunk. A seed whose loss or parameters turn non-finite is frozen at its last
finite parameters and marked diverged; the other seeds train on unaffected.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, PartitionSpec

from tcblran_jax import averaging
from tcblran_jax import losses as losses_lib
from tcblran_jax import model as model_lib
from tcblran_jax import pieces
from tcblran_jax.windows import Series, Windows


class Start(NamedTuple):
    """What initialising the pieces reads (`run.fitted_model`): `fitted`, the host-side fit of the
    pieces (arrays; `{}` for the paper's), and `data`, the scaled training trajectories `(ys, us)`
    (None where no piece reads them)."""

    data: Any = None
    fitted: Any = None


class Best(NamedTuple):
    """Early stopping's choice so far: the parameters of lowest validation error, that error, and
    the epochs trained when they were reached (0: the initial parameters)."""

    params: model_lib.Params
    error: jax.Array  # float32
    epoch: jax.Array  # int32


class TrainState(NamedTuple):
    """One seed's training state (stacked along a leading seed axis for several)."""

    params: model_lib.Params
    opt_state: Any  # optax state of `StepConfig.optimizer`
    diverged: jax.Array  # bool: frozen at its last finite parameters
    diverged_epoch: jax.Array  # int32: the epoch it diverged in, -1 if it did not
    shuffle_key: jax.Array  # uint32 key data of the batch-order key
    best: Best | None = None  # with early stopping only

    def tree(self) -> dict:
        """The state as a dict for a checkpoint, without the fields a run does not keep."""
        return {k: v for k, v in self._asdict().items() if v is not None}


@dataclasses.dataclass(frozen=True)
class StepConfig:
    """The static part of a train step (hashable)."""

    spec: model_lib.ModelSpec
    weights: losses_lib.LossWeights
    batch_size: int
    num_blocks: int
    tc_start_epoch: int
    lr: float
    lr_decay: float
    decay_epochs: tuple[int, ...]
    weight_decay: float
    grad_clip: float
    ema_decay: float = 0.0  # static: 0 keeps no parameter average at all
    early_stopping: bool = False  # static: keep the parameters of lowest validation error (`Best`)
    stop_on: str = "prediction"  # static: `validation_error`'s score
    method: pieces.Optimizer = pieces.DEFAULTS["optimizer"]  # `train.optimizer`

    def learning_rate(self, epoch: int) -> float:
        """The learning rate during `epoch` (host side, for the metrics)."""
        return float(self.lr * self.lr_decay ** sum(epoch >= d for d in self.decay_epochs if d > 0))

    @property
    def optimizer(self) -> optax.GradientTransformation:
        """Global-norm clipping, then the optimiser (`method`: the paper's AdamW) under the
        piecewise-constant schedule (in steps), then the parameters' moving average where `ema_decay > 0`.

        The learning rate, decay factor, weight decay and clip norm may be traced values (see
        `hyperparameters`); the decay steps are static.
        """
        boundaries = sorted({int(e) * self.num_blocks for e in self.decay_epochs if e > 0})
        lr, decay = self.lr, self.lr_decay

        def schedule(count):  # optax.piecewise_constant_schedule, for a traced rate and factor
            v = lr
            for threshold in boundaries:
                indicator = jnp.maximum(0.0, jnp.sign(threshold - count))
                v = v * indicator + (1 - indicator) * decay * v
            return v

        average = [averaging.parameter_average(self.ema_decay)] if self.ema_decay > 0 else []
        frozen = [optax.masked(optax.set_to_zero(), lambda p: frozen_leaves(self.spec, p))] if has_constants(self.spec) else []
        return optax.chain(
            optax.clip_by_global_norm(self.grad_clip),
            self.method.transform(self, schedule),
            *frozen,  # after the optimiser: its weight decay moves no constant either
            *average,
        )


def has_constants(spec: model_lib.ModelSpec) -> bool:
    """Whether a piece of `spec` holds constants the optimiser must leave alone (a fixed dictionary)."""
    return spec.lift.has_constants or spec.readout.has_constants or spec.operator.has_constants


def frozen_leaves(spec: model_lib.ModelSpec, params):
    """True for each leaf of `params` that is a constant of its piece."""
    return {"encoder": spec.lift.frozen(params["encoder"]), "decoder": spec.readout.frozen(params["decoder"]),
            **spec.operator.frozen(params)}


# The numbers a compiled chunk takes as arguments rather than constants, so that grid settings
# differing only in them (BLRAN / tcBLRAN, clean / noisy, pendulum / Duffing, Table I weights)
# share one executable. (`gamma_stab` and `gamma_ed` stay static: at 0 their terms are not traced at all.)
TRACED = ("lr", "lr_decay", "weight_decay", "grad_clip", "tc_start_epoch")
TRACED_WEIGHTS = ("gamma_id", "gamma_fwd", "gamma_tc", "stab_radius", "u_bound")


def hyperparameters(cfg: StepConfig) -> dict:
    """The traced values of `cfg` as scalars (`tc_start_epoch` int32, the rest float32)."""
    values = {k: getattr(cfg, k) for k in TRACED} | {k: getattr(cfg.weights, k) for k in TRACED_WEIGHTS}
    return {k: jnp.asarray(v, jnp.int32 if k == "tc_start_epoch" else jnp.float32) for k, v in values.items()}


def compile_key(cfg: StepConfig) -> StepConfig:
    """`cfg` with its traced values blanked: the static part a compiled chunk is keyed on."""
    weights = dataclasses.replace(cfg.weights, **dict.fromkeys(TRACED_WEIGHTS, 0.0))
    return dataclasses.replace(cfg, weights=weights, **dict.fromkeys(TRACED, 0))


def with_hyperparameters(cfg: StepConfig, hyper: dict) -> StepConfig:
    """`cfg` carrying the (traced) values of `hyper`; the inverse of `compile_key`."""
    weights = dataclasses.replace(cfg.weights, **{k: hyper[k] for k in TRACED_WEIGHTS})
    return dataclasses.replace(cfg, weights=weights, **{k: hyper[k] for k in TRACED})


@functools.partial(jax.jit, static_argnames=("root_seed", "num_seeds"))
def seed_keys(root_seed: int, num_seeds: int) -> tuple[jax.Array, jax.Array]:
    """Per-seed init and shuffle keys; seed s gets the same keys whatever the seed count. One compiled
    program (integer arithmetic: the same bits as op by op), not the five small ones op by op compiles."""
    root = jax.random.key(root_seed)
    idx = jnp.arange(num_seeds)
    init = jax.vmap(lambda s: jax.random.fold_in(jax.random.fold_in(root, 0), s))(idx)
    shuffle = jax.vmap(lambda s: jax.random.fold_in(jax.random.fold_in(root, 1), s))(idx)
    return init, shuffle


def model_params(state: TrainState) -> model_lib.Params:
    """The parameters a run evaluates and saves: early stopping's choice where it runs, else the
    moving average where one is kept, else the last step's."""
    return trained_params(state) if state.best is None else state.best.params


def trained_params(state: TrainState) -> model_lib.Params:
    """The parameters training has reached: their moving average where one is kept, else the last step's."""
    average = averaging.averaged(state.opt_state)
    return state.params if average is None else average


def with_model_params(state: TrainState, params) -> TrainState:
    """`state` whose `model_params` are `params` (an operator's refit after training)."""
    if state.best is not None:
        return state._replace(best=state.best._replace(params=params))
    if averaging.averaged(state.opt_state) is not None:
        return state._replace(opt_state=averaging.replace_average(state.opt_state, params))
    return state._replace(params=params)


def validation_error(cfg: StepConfig, params, stop: Windows):
    """The `k_m`-step prediction error (`losses.forward_loss`) of `params` on held-out windows `stop`;
    with `stop_on="input_correlation"`, plus the errors' cross-correlation with past inputs
    (`pieces.InputCorrelation`, the correlation test of Ljung 1999 section 16.6)."""
    spec, k_m = cfg.spec, cfg.weights.k_m
    y, u, mask = stop
    z = model_lib.latent_rollout(spec, params, model_lib.encode(spec, params, y[:, 0]), u[:, :k_m])
    y_hat = model_lib.decode(spec, params, z)
    error = losses_lib.forward_loss(y_hat, y, mask, k_m)
    if cfg.stop_on == "input_correlation":
        error = error + pieces.InputCorrelation()(spec, params, stop, z, y_hat)
    return error


def keep_best(state: TrainState, cfg: StepConfig, stop: Windows, epochs_done) -> tuple[TrainState, jax.Array]:
    """`state` with its `best` replaced where the parameters trained so far have a lower (finite)
    validation error; and that error."""
    params = trained_params(state)
    error = validation_error(cfg, params, stop)
    better = jnp.isfinite(error) & (error < state.best.error) & ~state.diverged
    pick = lambda new, old: jnp.where(better, new, old)  # noqa: E731
    best = Best(jax.tree.map(pick, params, state.best.params), pick(error, state.best.error),
                pick(jnp.asarray(epochs_done, jnp.int32), state.best.epoch))
    return state._replace(best=best), error


@functools.partial(jax.jit, static_argnames=("cfg",))
def start_best(state: TrainState, stop: Windows, *, cfg: StepConfig) -> TrainState:
    """Stacked states whose `best` is their initial parameters, with their validation error."""
    def one(st):
        params = trained_params(st)
        return st._replace(best=Best(params, validation_error(cfg, params, stop), jnp.zeros((), jnp.int32)))

    return jax.vmap(one)(state)


def _all_finite(tree) -> jax.Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


def stores_once_per_epoch(cfg: StepConfig) -> bool:
    """Whether the operator's `project` may run only at an epoch's last step: it stores the fit that
    `for_batch` redoes on every batch (`Operator.stores_fit`), which the loss never reads, and no
    parameter average (`ema_decay`) reads it after each step either. What reads it (validation,
    checkpoints, the final refit) comes after the epoch, so the stored values are the same."""
    return cfg.spec.operator.stores_fit and cfg.ema_decay == 0


def _project(cfg: StepConfig, params, batch: Windows, store):
    """`params` after the operator's `project` on `batch`; skipped (a branch) where `store` is false
    and `stores_once_per_epoch(cfg)`."""
    def project(p):
        return cfg.spec.operator.project(cfg.spec, p, lambda ys: model_lib.encode(cfg.spec, p, ys), batch)

    if not stores_once_per_epoch(cfg):
        return project(params)
    return jax.lax.cond(store, project, lambda p: p, params)


def train_step(state: TrainState, batch: Windows, epoch, *, cfg: StepConfig, store=True) -> tuple[TrainState, dict]:
    """Loss, gradients, clipping and AdamW update for one seed; `(state, metrics)`. `store`: whether
    this step must leave the operator's stored fit (`stores_once_per_epoch`): the epoch's last does."""
    tc_on = epoch >= cfg.tc_start_epoch
    (loss, terms), grads = jax.value_and_grad(losses_lib.total_loss, argnums=1, has_aux=True)(
        cfg.spec, state.params, batch, cfg.weights, tc_on
    )
    updates, opt_state = cfg.optimizer.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    params = _project(cfg, params, batch, store)
    ok = jnp.isfinite(loss) & _all_finite(params) & ~state.diverged
    keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, old)
    newly_diverged = ~ok & ~state.diverged
    state = TrainState(
        params=keep(params, state.params),
        opt_state=keep(opt_state, state.opt_state),
        diverged=state.diverged | newly_diverged,
        diverged_epoch=jnp.where(newly_diverged, epoch, state.diverged_epoch),
        shuffle_key=state.shuffle_key,
        best=state.best,
    )
    metrics = {"loss": loss, **terms, "grad_norm": optax.global_norm(grads)}
    return state, metrics


def run_epochs(state: TrainState, windows: Windows, first_epoch, *, cfg: StepConfig, num_epochs: int,
               stop: Windows | None = None):
    """`num_epochs` epochs for one seed from `first_epoch`; per-epoch mean metrics `(num_epochs,)`.
    With the held-out windows `stop` (early stopping), each epoch ends with `keep_best`."""
    key = jax.random.wrap_key_data(state.shuffle_key)
    m = cfg.batch_size

    def epoch_body(state, epoch):
        order = jax.random.permutation(jax.random.fold_in(key, epoch), cfg.num_blocks)

        def block_body(state, xs):
            block, last = xs
            return train_step(state, batch_of(windows, block * m, m, cfg.weights.horizon), epoch, cfg=cfg, store=last)

        last = jnp.arange(cfg.num_blocks) == cfg.num_blocks - 1
        state, metrics = jax.lax.scan(block_body, state, (order, last))
        metrics = jax.tree.map(jnp.mean, metrics)
        if stop is not None:
            state, metrics["loss/validation"] = keep_best(state, cfg, stop, epoch + 1)
        return state, metrics

    epochs = first_epoch + jnp.arange(num_epochs, dtype=jnp.int32)
    return jax.lax.scan(epoch_body, state, epochs)


def batch_of(data, first, size: int, horizon: int) -> Windows:
    """The `size` windows from the `first`-th of `data`: materialised `Windows` sliced, or a
    `Series` gathered by index (`windows.Series.block`): the same arrays either way."""
    if isinstance(data, Series):
        return data.block(first, size, horizon)
    return jax.tree.map(lambda v: jax.lax.dynamic_slice_in_dim(v, first, size, axis=0), data)


def run_epochs_seeds(state, windows, first_epoch, stop=None, *, cfg: StepConfig, num_epochs: int,
                     mesh: Mesh | None = None, batching: str = "vmap"):
    """`run_epochs` over the leading seed axis of `state`; metrics `(S, num_epochs)`.

    The seed axis is split across `mesh` (one shard of seeds per device); on each device the
    local seeds are batched by `vmap`, or run one after another by `lax.map` (`batching="map"`).
    Both give every seed exactly its single-seed computation. Compiles once per `compile_key(cfg)`.
    """
    return run_chunk(state, windows, first_epoch, hyperparameters(cfg), stop, cfg=compile_key(cfg),
                     num_epochs=num_epochs, mesh=mesh, batching=batching)


@functools.partial(jax.jit, static_argnames=("cfg", "num_epochs", "mesh", "batching"), donate_argnums=0)
def run_chunk(state, windows, first_epoch, hyper, stop=None, *, cfg: StepConfig, num_epochs: int,
              mesh: Mesh | None = None, batching: str = "vmap"):
    """`run_epochs_seeds` as one jitted program: `cfg` static (a `compile_key`), `hyper` traced;
    `stop` the held-out windows of early stopping (None: none)."""

    def one(state, windows, first_epoch, hyper, *held):
        return run_epochs(state, windows, first_epoch, cfg=with_hyperparameters(cfg, hyper), num_epochs=num_epochs,
                          stop=held[0] if held else None)

    held = () if stop is None else (stop,)
    return seedwise(one, (state,), (windows, first_epoch, hyper, *held), mesh=mesh, batching=batching)


def seedwise(fn, seeded: tuple, shared: tuple, *, mesh: Mesh | None, batching: str):
    """`fn(*one_seed_of(seeded), *shared)` for every seed along the leading axis of `seeded`.

    The seed axis is split across `mesh` (one shard of seeds per device); on each device the local
    seeds are batched by `vmap`, or run one after another by `lax.map` (`batching="map"`). Every
    output has the seed axis first.
    """

    def local(*args):
        mine, common = args[:len(seeded)], args[len(seeded):]
        if batching == "vmap":
            return jax.vmap(fn, in_axes=(0,) * len(mine) + (None,) * len(common))(*args)
        if batching == "map":
            return jax.lax.map(lambda one: fn(*one, *common), mine)
        raise ValueError(f"batching={batching!r}; allowed: ['vmap', 'map']")

    if mesh is None or mesh.size == 1:
        return local(*seeded, *shared)
    seeds = PartitionSpec("seeds")
    return jax.shard_map(local, mesh=mesh, in_specs=(seeds,) * len(seeded) + (PartitionSpec(),) * len(shared),
                         out_specs=seeds)(*seeded, *shared)


def init_seeds(init_keys, shuffle_keys, *, cfg: StepConfig, start: Start = Start()) -> TrainState:
    """Stacked training states (host arrays): parameters, optimiser state, divergence flags, shuffle keys.

    Each seed is one call of a single compiled one-seed program (per `compile_key(cfg)`: the
    optimiser state's structure does not depend on the traced values). Vmapped, the same init
    compiled for 5 s on a 2-core CPU (the random draws), against 2 s for one seed and
    milliseconds per call; the numbers are the same either way. `start` is what the pieces'
    initialisation reads.
    """
    key = compile_key(cfg)
    states = [_init_seed(init_keys, shuffle_keys, s, start.data, start.fitted, cfg=key)
              for s in range(init_keys.shape[0])]
    return jax.tree.map(lambda *leaves: np.stack(leaves), *states)


def abstract_seeds(cfg: StepConfig, num_seeds: int, start: Start = Start(), stop: Windows | None = None) -> TrainState:
    """The shapes and dtypes of `init_seeds`' stacked states (after `start_best` with early
    stopping's windows `stop`), traced, not computed: what a program is compiled for ahead of them."""
    key = compile_key(cfg)
    rng = jax.eval_shape(lambda: jax.random.key(0))  # a key's type, without running anything
    one = jax.eval_shape(functools.partial(init_one_seed, cfg=key), rng, rng, start.data, start.fitted)
    stacked = jax.tree.map(lambda a: jax.ShapeDtypeStruct((num_seeds, *a.shape), a.dtype), one)
    return stacked if stop is None else jax.eval_shape(functools.partial(start_best, cfg=key), stacked, stop)


def init_one_seed(init_key, shuffle_key, data, fitted, *, cfg: StepConfig) -> TrainState:
    """One seed's initial training state (traced; `init_seeds` runs it compiled)."""
    params = model_lib.init_params(cfg.spec, init_key, data, fitted)
    return TrainState(params=params, opt_state=cfg.optimizer.init(params), diverged=jnp.zeros((), bool),
                      diverged_epoch=jnp.full((), -1, jnp.int32), shuffle_key=jax.random.key_data(shuffle_key))


# LLVM's level 1 instead of XLA's default compiles the init in 60-70 % of the time (the random draws'
# many small loops) with the same bits (tests/test_train.py); the step's program is not: there level 1
# compiles no faster and its floats differ.
INIT_COMPILER_OPTIONS = {"xla_backend_optimization_level": 1}


def _init_seed_of(init_keys, shuffle_keys, seed, data, fitted, *, cfg: StepConfig) -> TrainState:
    """Seed `seed`'s initial state from every seed's keys: the keys are picked inside the program, not
    by two more small programs compiled for eager indexing."""
    return init_one_seed(init_keys[seed], shuffle_keys[seed], data, fitted, cfg=cfg)


_init_seed = jax.jit(_init_seed_of, static_argnames=("cfg",), compiler_options=INIT_COMPILER_OPTIONS)


@functools.partial(jax.jit, static_argnames=("spec",))
def finalize_seeds(params, data, *, spec: model_lib.ModelSpec):
    """Every seed's parameters after its operator's `finalize` on the scaled training trajectories
    `data = (ys, us)` (a least-squares operator's refit on all of them)."""

    def one(p):
        zs = tuple(model_lib.encode(spec, p, y) for y in data[0])
        return spec.operator.finalize(spec, p, pieces.Encoded(zs, tuple(data[0]), tuple(data[1])))

    return jax.vmap(one)(params)


def windows_to_device(windows: Windows, horizon: int) -> Windows:
    """Training windows as float32 device arrays (the mask stays bool)."""
    return Windows(y=jnp.asarray(windows.y, jnp.float32), u=jnp.asarray(windows.u[:, :horizon], jnp.float32),
                   mask=jnp.asarray(windows.mask))


