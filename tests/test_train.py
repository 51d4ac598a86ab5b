"""Training: one compile per chunk shape, vmapped seeds = separate runs, loss goes down, checkpoints,
the learning-rate schedule and divergence containment."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from tcblran_jax import averaging
from tcblran_jax import windows as windows_lib
from tcblran_jax import checkpoint as ckpt_lib
from tcblran_jax import atomic
from tcblran_jax import config as config_lib
from tcblran_jax import data as data_lib
from tcblran_jax import run as run_lib
from tcblran_jax import losses as losses_lib
from tcblran_jax import model as model_lib
from tcblran_jax import train as train_lib
from tcblran_jax import trainer as trainer_lib

# a tiny problem for the mechanics: 16 samples, 4 observation channels, batches of 4 (4 blocks)
SPEC = model_lib.ModelSpec(obs_dim=4, input_dim=1, latent_dim=3, hidden=8, depth=2)
WEIGHTS = losses_lib.LossWeights(k_m=3, k_tm=2, gamma_id=1.0, gamma_fwd=1.0, gamma_tc=0.5)


def _step_config(**changes):
    kw = dict(spec=SPEC, weights=WEIGHTS, batch_size=4, num_blocks=4, tc_start_epoch=0, lr=0.01, lr_decay=0.5,
              decay_epochs=(3,), weight_decay=0.1, grad_clip=0.05)
    kw.update(changes)
    return train_lib.StepConfig(**kw)


CFG = _step_config()


def _windows(horizon=WEIGHTS.horizon):
    t = 0.3 * np.arange(16)
    y = np.stack([np.sin(t), np.cos(1.3 * t), 0.5 * np.sin(0.7 * t + 1), 0.2 * t / t.max()], axis=1)
    u = 0.15 * np.sin(2.1 * t[:-1])[:, None]
    y = data_lib.Scaler.fit(y).scale(y)
    return train_lib.windows_to_device(windows_lib.training_windows(y, u, horizon), horizon)


WINDOWS = _windows()


def _copy(tree):
    """A fresh copy (run_epochs_seeds donates its state argument)."""
    return jax.tree.map(lambda x: jnp.array(x, copy=True), tree)


def _host(tree):
    return jax.tree.map(lambda x: np.array(x, copy=True), tree)


def _seed(tree, s):
    return jax.tree.map(lambda x: x[s], tree)


@pytest.fixture(scope="module")
def state3():
    init_keys, shuffle_keys = train_lib.seed_keys(0, 3)
    return _host(train_lib.init_seeds(init_keys, shuffle_keys, cfg=CFG))


# ------------------------------------------------- compilation


def test_chunk_is_compiled_once_for_a_shape(state3, monkeypatch):
    traces = []
    real = train_lib.run_epochs

    def counting(*args, **kwargs):
        traces.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(train_lib, "run_epochs", counting)
    before = train_lib.run_chunk._cache_size()
    state, m1 = train_lib.run_epochs_seeds(_copy(state3), WINDOWS, jnp.int32(0), cfg=CFG, num_epochs=3)
    # at most one trace and one new executable for this shape (none if another test compiled it already)
    assert len(traces) <= 1 and train_lib.run_chunk._cache_size() == before + len(traces)
    size, count = train_lib.run_chunk._cache_size(), len(traces)
    state, m2 = train_lib.run_epochs_seeds(state, WINDOWS, jnp.int32(3), cfg=CFG, num_epochs=3)
    state, m3 = train_lib.run_epochs_seeds(state, WINDOWS, jnp.int32(6), cfg=CFG, num_epochs=3)
    assert len(traces) == count, "a later chunk (another first epoch, same shapes) retraced"
    assert train_lib.run_chunk._cache_size() == size, "a later chunk compiled again"
    assert m1["loss"].shape == (3, 3) and m3["loss"].shape == (3, 3)
    assert np.all(np.isfinite(np.asarray(m3["loss"])))
    # the chunks trained: the losses went down from chunk to chunk
    assert np.all(np.asarray(m3["loss"])[:, -1] < np.asarray(m1["loss"])[:, 0])
    # and a different chunk length is a different program (the trace counter does see traces)
    train_lib.run_epochs_seeds(state, WINDOWS, jnp.int32(9), cfg=CFG, num_epochs=1)
    assert len(traces) == count + 1


@pytest.mark.slow  # four compiles and runs (about 30 s on 2 cores)
def test_settings_differing_in_traced_values_share_one_executable(state3):
    """lr, decay factor, weight decay, clip norm, tc start and the loss weights are arguments, not
    constants: changing them reuses the executable and gives what a fresh config of those values
    gives (checked against the traced schedule and the loss, not against itself)."""
    other = _step_config(lr=0.003, lr_decay=0.3, weight_decay=0.02, grad_clip=0.5, tc_start_epoch=1,
                         weights=losses_lib.LossWeights(k_m=3, k_tm=2, gamma_id=0.5, gamma_fwd=2.0, gamma_tc=1.5))
    assert train_lib.compile_key(other) == train_lib.compile_key(CFG)
    train_lib.run_epochs_seeds(_copy(state3), WINDOWS, jnp.int32(0), cfg=CFG, num_epochs=2)
    size = train_lib.run_chunk._cache_size()
    out, metrics = train_lib.run_epochs_seeds(_copy(state3), WINDOWS, jnp.int32(0), cfg=other, num_epochs=2)
    assert train_lib.run_chunk._cache_size() == size, "a change of traced values compiled again"
    # the same two epochs, written out step by step with the other config's constants
    st = _seed(_copy(state3), 0)
    key = jax.random.wrap_key_data(st.shuffle_key)
    params, opt_state = st.params, other.optimizer.init(st.params)
    for epoch in range(2):
        for block in np.asarray(jax.random.permutation(jax.random.fold_in(key, epoch), 4)):
            batch = jax.tree.map(lambda v: v[4 * block : 4 * block + 4], WINDOWS)
            weights = other.weights if epoch >= 1 else dataclasses.replace(other.weights, gamma_tc=0.0)
            grads = jax.grad(lambda p: losses_lib.total_loss(SPEC, p, batch, weights)[0])(params)
            updates, opt_state = other.optimizer.update(grads, opt_state, params)
            params = optax.apply_updates(params, updates)
    for got, want in zip(jax.tree.leaves(_seed(out.params, 0)), jax.tree.leaves(params)):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=2e-5, atol=1e-7)


# ------------------------------------------------- seeds


def test_the_init_compiler_options_keep_the_default_levels_bits(state3):
    """`train.INIT_COMPILER_OPTIONS` shorten the init's compile; its numbers are XLA's default level's."""
    init_keys, shuffle_keys = train_lib.seed_keys(0, 3)
    default_level = jax.jit(train_lib.init_one_seed, static_argnames=("cfg",))
    for s in range(3):
        ref = default_level(init_keys[s], shuffle_keys[s], None, None, cfg=train_lib.compile_key(CFG))
        for ours, theirs in zip(jax.tree.leaves(_seed(state3, s)), jax.tree.leaves(ref)):
            np.testing.assert_array_equal(ours, np.asarray(theirs))


def test_seed_keys_do_not_depend_on_the_seed_count():
    i3, s3 = train_lib.seed_keys(7, 3)
    i5, s5 = train_lib.seed_keys(7, 5)
    np.testing.assert_array_equal(jax.random.key_data(i3), jax.random.key_data(i5[:3]))
    np.testing.assert_array_equal(jax.random.key_data(s3), jax.random.key_data(s5[:3]))
    data = np.asarray(jax.random.key_data(i5))
    assert len({tuple(r) for r in data}) == 5  # distinct per seed
    assert not np.array_equal(np.asarray(jax.random.key_data(i3)), np.asarray(jax.random.key_data(s3)))
    assert not np.array_equal(np.asarray(jax.random.key_data(train_lib.seed_keys(8, 3)[0])), np.asarray(jax.random.key_data(i3)))


def test_vmapped_seeds_equal_separate_runs(state3):
    epochs = 3
    out3, metrics3 = train_lib.run_epochs_seeds(_copy(state3), WINDOWS, jnp.int32(0), cfg=CFG, num_epochs=epochs)
    out3 = _host(out3)
    init_keys, shuffle_keys = train_lib.seed_keys(0, 3)
    for s in range(3):
        one = train_lib.init_seeds(init_keys[s : s + 1], shuffle_keys[s : s + 1], cfg=CFG)
        # the same initial state as seed s of the stacked run
        for a, b in zip(jax.tree.leaves(_host(one.params)), jax.tree.leaves(state3.params)):
            np.testing.assert_array_equal(a[0], b[s])
        out1, metrics1 = train_lib.run_epochs_seeds(one, WINDOWS, jnp.int32(0), cfg=CFG, num_epochs=epochs)
        for a, b in zip(jax.tree.leaves(_host(out1.params)), jax.tree.leaves(out3.params)):
            np.testing.assert_allclose(a[0], b[s], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(metrics1["loss"])[0], np.asarray(metrics3["loss"])[s], rtol=1e-5)
    # the seeds are different models, and training changed them
    a = out3.params["A"]
    assert np.max(np.abs(a[0] - a[1])) > 1e-3
    assert np.max(np.abs(a - state3.params["A"])) > 1e-4


def test_short_run_reduces_every_seeds_loss(compose):
    cfg = config_lib.validate(compose(["system=pendulum", "model.hidden=32", "train.epochs=30", "train.seeds=2"]))
    dataset = run_lib.build_dataset(cfg)
    step_cfg = run_lib.step_config(cfg, dataset)
    assert step_cfg.num_blocks == 1 and step_cfg.batch_size == 32  # N_train = M = 32: one batch per epoch
    horizon = step_cfg.weights.horizon
    windows = train_lib.windows_to_device(
        windows_lib.training_windows(dataset.y_train_scaled, dataset.u_train, horizon), horizon)
    init_keys, shuffle_keys = train_lib.seed_keys(cfg.train.seed, cfg.train.seeds)
    state = train_lib.init_seeds(init_keys, shuffle_keys, cfg=step_cfg)
    params0 = _host(state.params)
    state, metrics = train_lib.run_epochs_seeds(state, windows, jnp.int32(0), cfg=step_cfg, num_epochs=30)
    loss = np.asarray(metrics["loss"])
    assert loss.shape == (2, 30)
    assert not np.any(np.asarray(state.diverged))
    # independently of the logged metrics: the full-window loss before vs after, per seed
    full = jax.jit(lambda p: losses_lib.total_loss(step_cfg.spec, p, windows, step_cfg.weights)[0])
    for s in range(2):
        before = float(full(_seed(params0, s)))
        after = float(full(jax.tree.map(lambda x: x[s], state.params)))
        assert after < 0.7 * before, f"seed {s}: loss {before:.4g} -> {after:.4g}"
        assert loss[s, -1] < loss[s, 0]


# ------------------------------------------------- checkpoints


def test_checkpoint_save_restore_is_exact(state3, tmp_path):
    ckpts = ckpt_lib.Checkpoints(str(tmp_path / "ck"))
    assert ckpts.latest_epoch() is None
    state = _host(state3)._asdict()
    ckpts.save(10, state, {"epoch": 10, "fingerprint": "abc123"})
    # a different state at a later epoch, so restore(10) must pick the right one
    later = jax.tree.map(lambda x: x + 1 if x.dtype.kind == "f" else x, state)
    ckpts.save(20, later, {"epoch": 20, "fingerprint": "abc123"})
    assert ckpts.latest_epoch() == 20
    assert ckpts.all_epochs() == [10, 20]
    ckpts.close()

    reopened = ckpt_lib.Checkpoints(str(tmp_path / "ck"))
    restored, meta = reopened.restore(10, state)
    assert meta == {"epoch": 10, "fingerprint": "abc123"}
    assert jax.tree.structure(restored) == jax.tree.structure(state)
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(state)[0], jax.tree.leaves(restored)):
        assert np.asarray(b).dtype == a.dtype, path
        np.testing.assert_array_equal(np.asarray(b), a, err_msg=str(path))
    restored20, meta20 = reopened.restore(20, state)
    assert meta20["epoch"] == 20
    np.testing.assert_array_equal(restored20["params"]["A"], later["params"]["A"])
    reopened.close()

    # training resumes from the restored state exactly as from the original
    a, _ = train_lib.run_epochs_seeds(_copy(state3), WINDOWS, jnp.int32(0), cfg=CFG, num_epochs=3)
    b, _ = train_lib.run_epochs_seeds(train_lib.TrainState(**jax.tree.map(jnp.asarray, restored)), WINDOWS, jnp.int32(0), cfg=CFG, num_epochs=3)
    for x, y in zip(jax.tree.leaves(_host(a)), jax.tree.leaves(_host(b))):
        np.testing.assert_array_equal(x, y)


def test_checkpoint_keeps_at_most_max_to_keep(state3, tmp_path):
    ckpts = ckpt_lib.Checkpoints(str(tmp_path / "ck"), max_to_keep=2)
    small = {"x": np.arange(3.0)}
    for e in (1, 2, 3):
        ckpts.save(e, small, {"epoch": e})
    assert ckpts.all_epochs() == [2, 3]
    restored, meta = ckpts.restore(3, small)
    np.testing.assert_array_equal(restored["x"], small["x"])
    ckpts.close()


def test_checkpoint_due_every_so_many_epochs_but_not_too_often():
    run = config_lib.RunConfig(checkpoint_every=100, checkpoint_min_s=10.0)
    assert [e for e in range(50, 650, 50) if trainer_lib.checkpoint_due(e, 600, run, since_last_s=11.0)] == [
        100, 200, 300, 400, 500, 600]
    assert [e for e in range(50, 650, 50) if trainer_lib.checkpoint_due(e, 600, run, since_last_s=9.0)] == [600]
    assert trainer_lib.checkpoint_due(100, 600, dataclasses.replace(run, checkpoint_min_s=0.0), since_last_s=0.0)


def test_a_reader_changes_nothing_in_the_checkpoint_folder(tmp_path):
    missing = tmp_path / "missing"
    reader = ckpt_lib.Checkpoints(str(missing), read_only=True)
    assert reader.latest_epoch() is None and not missing.exists()
    reader.close()
    writer = ckpt_lib.Checkpoints(str(tmp_path / "ck"))
    writer.save(1, {"x": np.arange(3.0)}, {"epoch": 1})
    writer.close()
    half_written = tmp_path / "ck" / "2.orbax-checkpoint-tmp-7"  # what a run killed mid-save leaves
    half_written.mkdir()
    reader = ckpt_lib.Checkpoints(str(tmp_path / "ck"), read_only=True)
    assert reader.all_epochs() == [1]
    reader.close()
    assert half_written.is_dir()
    writer = ckpt_lib.Checkpoints(str(tmp_path / "ck"))
    writer.save(3, {"x": np.arange(3.0)}, {"epoch": 3})
    writer.close()
    assert not half_written.exists()


@pytest.mark.parametrize("min_s, epochs", [(0.0, [5, 10]), (3600.0, [10])])
def test_a_run_checkpoints_at_most_so_often(tmp_path, min_s, epochs):
    cfg = config_lib.to_config({"train": {"seeds": 1, "epochs": 10}, "model": {"hidden": 8}, "peers": [],
                                "run": {"log_every": 5, "checkpoint_every": 5, "checkpoint_min_s": min_s}})
    run_lib.train_and_evaluate(cfg, str(tmp_path))
    timing = atomic.read_json(str(tmp_path / "timing.json"))
    ckpts = ckpt_lib.Checkpoints(str(tmp_path / "checkpoints"), read_only=True)
    assert (timing["checkpoints"], ckpts.all_epochs()) == (len(epochs), epochs)
    ckpts.close()


# ------------------------------------------------- learning-rate schedule


def _effective_lr(cfg: train_lib.StepConfig, num_steps: int) -> np.ndarray:
    """The step size of each update, read off the optimizer: with a constant gradient, no weight
    decay, Adam's bias-corrected ratio m_hat / sqrt(v_hat) is exactly 1, so the update is -lr(step)."""
    opt = cfg.optimizer
    params = {"w": jnp.zeros(())}
    grads = {"w": jnp.full((), 0.04)}  # below the clip norm

    def body(carry, _):
        p, s = carry
        updates, s = opt.update(grads, s, p)
        return (optax.apply_updates(p, updates), s), -updates["w"]

    _, lrs = jax.lax.scan(body, (params, opt.init(params)), None, length=num_steps)
    return np.asarray(lrs, np.float64)


def test_learning_rate_halves_at_the_decay_epochs():
    decay_epochs = (30, 100, 200, 400)
    num_blocks = 4  # vdp: four batches per epoch
    cfg = _step_config(num_blocks=num_blocks, lr=0.01, decay_epochs=decay_epochs, weight_decay=0.0)
    epochs = 450
    lrs = _effective_lr(cfg, epochs * num_blocks).reshape(epochs, num_blocks)
    expected = np.array([0.01 * 0.5 ** sum(e >= d for d in decay_epochs) for e in range(epochs)])
    np.testing.assert_allclose(lrs, np.repeat(expected[:, None], num_blocks, axis=1), rtol=1e-4)
    # spelled out at the boundaries
    for e, lr in ((0, 0.01), (29, 0.01), (30, 0.005), (99, 0.005), (100, 0.0025), (199, 0.0025), (200, 0.00125),
                  (399, 0.00125), (400, 0.000625), (449, 0.000625)):
        np.testing.assert_allclose(lrs[e], lr, rtol=1e-4, err_msg=f"epoch {e}")


def test_weight_decay_is_decoupled_adamw():
    """Zero gradient: Adam contributes nothing and the update is -lr * weight_decay * param."""
    cfg = _step_config(lr=0.01, weight_decay=0.1, decay_epochs=())
    opt = cfg.optimizer
    params = {"w": jnp.full((3,), 2.0)}
    updates, _ = opt.update({"w": jnp.zeros((3,))}, opt.init(params), params)
    np.testing.assert_allclose(np.asarray(updates["w"]), -0.01 * 0.1 * 2.0, rtol=1e-5)


def test_gradient_is_clipped_by_global_norm():
    """With b1 = 0.9, b2 = 0.999, Adam's first update is -lr * g/|g| elementwise whatever the clipping,
    so check the clip through the second update after a change of gradient direction and size."""
    cfg = _step_config(lr=0.01, weight_decay=0.0, decay_epochs=(), grad_clip=0.05)
    ref = optax.chain(optax.clip_by_global_norm(0.05), optax.adamw(0.01, weight_decay=0.0))
    noclip = optax.adamw(0.01, weight_decay=0.0)
    params = {"w": jnp.zeros((2,))}
    g1, g2 = {"w": jnp.array([3.0, -4.0])}, {"w": jnp.array([0.01, 0.02])}
    outs = []
    for opt in (cfg.optimizer, ref, noclip):
        s = opt.init(params)
        _, s = opt.update(g1, s, params)
        u2, _ = opt.update(g2, s, params)
        outs.append(np.asarray(u2["w"]))
    np.testing.assert_allclose(outs[0], outs[1], rtol=1e-6)
    assert np.max(np.abs(outs[0] - outs[2])) > 1e-4


def test_parameter_average_is_a_moving_average_of_the_steps_parameters():
    """The chain with the average gives the same updates as without it, and its average is the
    NumPy moving average of the parameters after each step, from the initial ones."""
    decay = 0.8
    cfg = _step_config(decay_epochs=(), ema_decay=decay)
    plain, averaged = _step_config(decay_epochs=()).optimizer, cfg.optimizer
    params = {"w": jnp.array([1.0, -2.0, 0.5])}
    state_plain, state_avg = plain.init(params), averaged.init(params)
    expected, p_plain, p_avg = np.asarray(params["w"], np.float64), params, params
    for k in range(6):
        grads = {"w": jnp.sin(p_plain["w"] * (k + 1))}
        u_plain, state_plain = plain.update(grads, state_plain, p_plain)
        u_avg, state_avg = averaged.update(grads, state_avg, p_avg)
        np.testing.assert_array_equal(np.asarray(u_avg["w"]), np.asarray(u_plain["w"]))
        p_plain, p_avg = optax.apply_updates(p_plain, u_plain), optax.apply_updates(p_avg, u_avg)
        expected = decay * expected + (1 - decay) * np.asarray(p_plain["w"], np.float64)
    np.testing.assert_allclose(np.asarray(averaging.averaged(state_avg)["w"]), expected, rtol=1e-6)
    assert averaging.averaged(state_plain) is None


@pytest.mark.slow  # CI's budget: run before resolving (pytest -m slow)
def test_training_keeps_the_average_beside_unchanged_parameters(state3):
    """Keeping the average leaves training's parameters bit-identical; `model_params` (what a run
    evaluates and saves) is the average, which differs from the last step's parameters."""
    cfg = dataclasses.replace(CFG, ema_decay=0.5)
    init_keys, shuffle_keys = train_lib.seed_keys(0, 3)
    start = train_lib.init_seeds(init_keys, shuffle_keys, cfg=cfg)
    out, _ = train_lib.run_epochs_seeds(start, WINDOWS, jnp.int32(0), cfg=cfg, num_epochs=2)
    ref, _ = train_lib.run_epochs_seeds(_copy(state3), WINDOWS, jnp.int32(0), cfg=CFG, num_epochs=2)
    np.testing.assert_array_equal(np.asarray(out.params["A"]), np.asarray(ref.params["A"]))
    model = np.asarray(train_lib.model_params(out)["A"])
    np.testing.assert_array_equal(model, np.asarray(averaging.averaged(out.opt_state)["A"]))
    assert np.max(np.abs(model - np.asarray(out.params["A"]))) > 1e-5
    assert train_lib.model_params(ref) is ref.params


# ------------------------------------------------- divergence containment


def _inject(state, seed, how):
    state = _host(state)
    if how == "nan_update":  # a NaN in the optimiser moments: the next update makes NaN parameters
        mu = state.opt_state[1][0].mu
        mu["A"][seed] = np.nan
    elif how == "overflow":  # finite parameters whose rollout overflows: a non-finite loss
        state.params["A"][seed] *= 1e30
    return state


@pytest.mark.parametrize("how", ["nan_update", "overflow"])
def test_divergence_is_contained_to_its_seed(state3, how):
    first_epoch, epochs = 5, 3
    clean, clean_metrics = train_lib.run_epochs_seeds(_copy(state3), WINDOWS, jnp.int32(first_epoch), cfg=CFG,
                                                      num_epochs=epochs)
    clean = _host(clean)
    assert not clean.diverged.any()
    np.testing.assert_array_equal(clean.diverged_epoch, [-1, -1, -1])

    injected = _inject(state3, 1, how)
    before = _host(injected.params)
    out, metrics = train_lib.run_epochs_seeds(jax.tree.map(jnp.asarray, injected), WINDOWS, jnp.int32(first_epoch),
                                              cfg=CFG, num_epochs=epochs)
    out = _host(out)
    np.testing.assert_array_equal(out.diverged, [False, True, False])
    np.testing.assert_array_equal(out.diverged_epoch, [-1, first_epoch, -1])
    # the diverged seed holds its last finite parameters
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(out.params)[0], jax.tree.leaves(before)):
        assert np.all(np.isfinite(a[1])), path
        np.testing.assert_array_equal(a[1], b[1], err_msg=str(path))
    # the other seeds are bit-identical to the run without the injection
    for a, b in zip(jax.tree.leaves(out.params), jax.tree.leaves(clean.params)):
        np.testing.assert_array_equal(a[[0, 2]], b[[0, 2]])
    for a, b in zip(jax.tree.leaves(out.opt_state), jax.tree.leaves(clean.opt_state)):
        np.testing.assert_array_equal(a[[0, 2]], b[[0, 2]])
    np.testing.assert_array_equal(np.asarray(metrics["loss"])[[0, 2]], np.asarray(clean_metrics["loss"])[[0, 2]])

    # a later chunk leaves it frozen, with its divergence epoch
    later, _ = train_lib.run_epochs_seeds(jax.tree.map(jnp.asarray, out), WINDOWS, jnp.int32(first_epoch + epochs),
                                          cfg=CFG, num_epochs=epochs)
    later = _host(later)
    np.testing.assert_array_equal(later.diverged_epoch, [-1, first_epoch, -1])
    for a, b in zip(jax.tree.leaves(later.params), jax.tree.leaves(before)):
        np.testing.assert_array_equal(a[1], b[1])
    assert np.max(np.abs(later.params["A"][0] - out.params["A"][0])) > 0  # seed 0 trains on
