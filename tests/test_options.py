"""Options beyond the paper's recipe: each has a known-answer test and leaves the default untouched."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tcblran_jax import config as config_lib
from tcblran_jax import evaluate as eval_lib
from tcblran_jax import run as run_lib
from tcblran_jax import trainer as trainer_lib
from tcblran_jax import losses as losses_lib
from tcblran_jax import model as model_lib
from tcblran_jax.windows import Windows

SPEC = model_lib.ModelSpec(obs_dim=6, input_dim=2, latent_dim=4, hidden=8)


@pytest.fixture
def params():
    return model_lib.init_params(SPEC, jax.random.key(1))


def _inputs(k=9, n=3):
    rng = np.random.default_rng(0)
    return jnp.asarray(rng.normal(size=(n, 6)), jnp.float32), jnp.asarray(rng.uniform(-0.15, 0.15, (n, k, 2)), jnp.float32)


def test_default_rollout_is_the_papers_bit_for_bit(params):
    y0, u = _inputs()
    plain = model_lib.decode(SPEC, params, model_lib.latent_rollout(SPEC, params, model_lib.encode(SPEC, params, y0), u))
    np.testing.assert_array_equal(model_lib.rollout(SPEC, params, y0, u), plain)
    np.testing.assert_array_equal(model_lib.rollout(SPEC, params, y0, u, reencode_every=50), plain)  # r > K


@pytest.mark.parametrize("every", [1, 3])
def test_reencoding_matches_a_python_loop(params, every):
    y0, u = _inputs()
    z = model_lib.encode(SPEC, params, y0)
    ys = [model_lib.decode(SPEC, params, z)]
    for k in range(u.shape[1]):
        z = model_lib.latent_step(SPEC, params, z, u[:, k])
        if (k + 1) % every == 0:
            z = model_lib.encode(SPEC, params, model_lib.decode(SPEC, params, z))
        ys.append(model_lib.decode(SPEC, params, z))
    expected = jnp.stack(ys, axis=1)
    np.testing.assert_allclose(model_lib.rollout(SPEC, params, y0, u, reencode_every=every), expected, rtol=1e-5, atol=1e-6)


def test_ensembles_are_the_mean_and_median_of_the_kept_seeds():
    y = np.random.default_rng(0).normal(size=(4, 3, 5, 2))
    y[2] = 1e9  # a diverged seed must not enter
    diverged = np.array([False, False, True, False])
    np.testing.assert_array_equal(eval_lib.ensemble(y, diverged, "mean"), y[[0, 1, 3]].mean(axis=0))
    np.testing.assert_array_equal(eval_lib.ensemble(y, diverged, "median"), np.median(y[[0, 1, 3]], axis=0))
    with pytest.raises(ValueError, match="ensemble"):
        eval_lib.ensemble(y, diverged, "mode")


def test_stability_penalty_known_answer():
    a = jnp.diag(jnp.array([1.2, 0.5, 0.1, 0.0]))
    b = jnp.zeros((1, 4, 4)).at[0, 0, 0].set(1.0)  # ||A + u B||_2 = 1.2 + u for u >= -0.7
    got = losses_lib.stability_penalty({"A": a, "B": b}, u_bound=0.1, radius=1.0)
    expected = 0.2**2 + 0.1**2 + 0.3**2  # u = 0, -0.1, +0.1
    np.testing.assert_allclose(got, expected, rtol=1e-5)
    stable = losses_lib.stability_penalty({"A": 0.5 * jnp.eye(4), "B": b}, u_bound=0.1, radius=1.0)
    assert float(stable) == 0.0


def test_stability_penalty_is_off_by_default_and_added_when_on(params):
    rng = np.random.default_rng(0)
    batch = Windows(y=jnp.asarray(rng.normal(size=(5, 4, 6)), jnp.float32),
                    u=jnp.asarray(rng.uniform(-0.1, 0.1, (5, 3, 2)), jnp.float32), mask=jnp.ones((5, 4), bool))
    w = losses_lib.LossWeights(k_m=3, k_tm=2)
    base, terms = losses_lib.total_loss(SPEC, params, batch, w)
    assert "loss/stab" not in terms
    big = dict(params, A=3.0 * params["A"])
    on = dataclasses.replace(w, gamma_stab=2.0, u_bound=0.1)
    loss_on, terms_on = losses_lib.total_loss(SPEC, big, batch, on)
    loss_off, _ = losses_lib.total_loss(SPEC, big, batch, w)
    assert float(terms_on["loss/stab"]) > 0
    np.testing.assert_allclose(loss_on, loss_off + 2.0 * terms_on["loss/stab"], rtol=1e-6)


def test_encode_decode_term_is_off_by_default_and_matches_a_loop_when_on(params):
    rng = np.random.default_rng(1)
    batch = Windows(y=jnp.asarray(rng.normal(size=(5, 4, 6)), jnp.float32),
                    u=jnp.asarray(rng.uniform(-0.1, 0.1, (5, 3, 2)), jnp.float32),
                    mask=jnp.asarray(rng.uniform(size=(5, 4)) > 0.3).at[:, 1].set(True))
    w = losses_lib.LossWeights(k_m=3, k_tm=2)
    base, terms = losses_lib.total_loss(SPEC, params, batch, w)
    assert "loss/ed" not in terms
    loss_on, terms_on = losses_lib.total_loss(SPEC, params, batch, dataclasses.replace(w, gamma_ed=0.5))
    z = np.asarray(model_lib.latent_rollout(SPEC, params, model_lib.encode(SPEC, params, batch.y[:, 0]), batch.u))
    per_k = []  # a loop over the steps and the windows whose target is in the data
    for k in range(1, 4):
        errs = [np.sum((np.asarray(model_lib.encode(SPEC, params, model_lib.decode(SPEC, params, z[j, k]))) - z[j, k]) ** 2)
                for j in range(5) if batch.mask[j, k]]
        if errs:
            per_k.append(np.mean(errs))
    np.testing.assert_allclose(terms_on["loss/ed"], 0.5 * np.mean(per_k), rtol=1e-5)
    np.testing.assert_allclose(loss_on, base + 0.5 * terms_on["loss/ed"], rtol=1e-6)


def test_training_length_in_steps(compose):
    cfg = compose(["train.steps=10"])
    assert trainer_lib.num_epochs(cfg, steps_per_epoch=4) == 3
    assert trainer_lib.num_epochs(compose([]), steps_per_epoch=4) == 600
    with pytest.raises(config_lib.ConfigError, match="train.steps"):
        config_lib.validate(compose(["train.steps=0"]))
    with pytest.raises(config_lib.ConfigError, match="model.reencode_every"):
        config_lib.validate(compose(["model.reencode_every=-1"]))


def test_spectral_norm_matches_numpy():
    mats = np.random.default_rng(3).normal(size=(5, 12, 12)).astype(np.float32) / 3
    got = jax.vmap(losses_lib.spectral_norm)(jnp.asarray(mats))
    np.testing.assert_allclose(got, np.linalg.norm(mats, ord=2, axis=(1, 2)), rtol=2e-3)


def test_tcblran_plus_is_table_one_plus_the_validated_options(compose):
    plus, paper = compose(["system=vdp", "noise=20db", "model=tcblran_plus"]), compose(["system=vdp", "noise=20db"])
    assert (plus.model.gamma_stab, plus.model.ensemble) == (1.0, "median")
    for field in ("hidden", "k_m", "k_tm", "gamma_fwd", "gamma_tc", "latent_dim"):
        assert getattr(plus.model, field) == getattr(paper.model, field), field
    assert (plus.train.weight_decay, plus.train.batch_size) == (paper.train.weight_decay, paper.train.batch_size)
    assert (paper.model.gamma_stab, paper.model.ensemble, paper.model.reencode_every) == (0.0, "none", None)


def test_several_training_trajectories_train_on_all_of_them(compose):
    one = compose(["train.seeds=1", "model.hidden=8"])
    three = compose(["train.seeds=1", "model.hidden=8", "data.train_trajectories=3"])
    ds1, ds3 = run_lib.build_dataset(one), run_lib.build_dataset(three)
    s1, s3 = run_lib.step_config(one, ds1), run_lib.step_config(three, ds3)
    assert (s1.num_blocks, s3.num_blocks) == (1, 3)  # one batch of 32 windows per trajectory per epoch
    bound = max(float(np.abs(u).max()) for _, u in ds3.train_trajectories)
    assert s3.weights.u_bound == bound and bound <= 0.15
    with pytest.raises(config_lib.ConfigError, match="data.train_trajectories"):
        config_lib.validate(compose(["data.train_trajectories=0"]))
    with pytest.raises(config_lib.ConfigError, match="data.train_trajectories"):
        config_lib.validate(compose(["system=from_file", "data.path=x.npz", "data.train_trajectories=2"]))
