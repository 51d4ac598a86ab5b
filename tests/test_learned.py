"""The trained model as a product: `learned.LearnedModel` loaded from a run folder."""

import dataclasses
import functools
import json
import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tcblran_jax import checkpoint as ckpt_lib
from tcblran_jax import config as config_lib
from tcblran_jax import evaluate as eval_lib
from tcblran_jax import inference
from tcblran_jax import learned, loading
from tcblran_jax import model as model_lib
from tcblran_jax import run as run_lib
from tcblran_jax.config import ConfigError
from tcblran_jax.data import DataError

from tests.helpers import REPO

TINY = {"train": {"seeds": 2, "epochs": 10}, "model": {"hidden": 16}, "peers": ["dmdc"],
        "run": {"log_every": 5, "checkpoint_every": 5, "checkpoint_min_s": 0}}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("tiny_run"))
    run_lib.train_and_evaluate(config_lib.to_config(TINY), out)
    return out


@pytest.fixture(scope="module")
def model(run_dir):
    return loading.load_run(run_dir)


@pytest.fixture(scope="module")
def inputs(model):
    """Raw initial observations inside the data's range and small inputs: y0 (5, n), u (5, 40, m)."""
    rng = np.random.default_rng(0)
    y0 = model.low + model.span * rng.uniform(0.2, 0.8, size=(5, model.obs_dim))
    return y0, rng.uniform(-0.15, 0.15, size=(5, 40, model.input_dim))


def _one_line(err) -> None:
    assert "\n" not in str(err.value) and str(err.value)


def _three_seeds(model, diverged):
    """A three-seed model: the run's two seeds and a perturbed copy of seed 0."""
    third = jax.tree.map(lambda x: x[:1] * 1.01, model.params)
    params = jax.tree.map(lambda a, b: np.concatenate([a, b]), model.params, third)
    return dataclasses.replace(model, params=params, diverged=diverged)


def test_metadata_is_the_runs(model, run_dir):
    results = loading.read_results(run_dir)
    assert model.num_seeds == 2 and model.diverged == (False, False)
    assert model.system == "pendulum" and model.dt == results["data"]["dt"] == 0.1
    assert (model.obs_dim, model.input_dim) == (results["data"]["obs_dim"], results["data"]["input_dim"])
    assert model.config == results["config"] and model.reencode_every is None
    assert model.spec == run_lib.model_spec(config_lib.to_config(results["config"]), run_lib.build_dataset(
        config_lib.to_config(results["config"])))
    np.testing.assert_array_equal(model.low, results["data"]["scaler"]["low"])
    assert model.A.shape == (2, 12, 12) and model.B.shape == (2, 1, 12, 12)


def test_predict_matches_evaluate_bit_for_bit_in_float64(model, inputs):
    y0, u = inputs
    with jax.enable_x64(True):
        y = np.asarray(model.predict(y0, u))
        reference = eval_lib.predict(model.spec, model.params, model.scaler, y0, u)
    assert y.dtype == np.float64 and y.shape == (2, 5, 41, model.obs_dim)
    np.testing.assert_array_equal(y, reference)


def test_predict_in_float32_by_default(model, inputs):
    y0, u = inputs
    y = model.predict(y0, u)
    reference = eval_lib.predict(model.spec, model.params, model.scaler, y0, u)
    assert y.dtype == jnp.float32
    np.testing.assert_allclose(y, reference, rtol=1e-5, atol=1e-5 * np.abs(reference).max())


def test_one_initial_condition_drops_the_batch_axis(model, inputs):
    y0, u = inputs
    close = functools.partial(np.testing.assert_allclose, rtol=1e-5, atol=1e-6)  # one IC is another matmul shape
    assert model.predict(y0[2], u[2]).shape == (2, 41, model.obs_dim)
    close(model.predict(y0[2], u[2]), model.predict(y0, u)[:, 2])
    close(model.predict(y0[2], u[2], "median"), model.predict(y0, u, "median")[2])


@pytest.mark.parametrize("diverged", [(False, False, False), (False, True, False), (True, True, True)])
def test_ensembles_are_numpy_mean_and_median_over_kept_seeds(model, inputs, diverged):
    three = _three_seeds(model, diverged)
    y0, u = inputs
    y = np.asarray(three.predict(y0, u))
    kept = [s for s, d in enumerate(diverged) if not d] or [0, 1, 2]
    assert three.kept == tuple(kept)
    np.testing.assert_allclose(three.predict(y0, u, "mean"), y[kept].mean(axis=0), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(three.predict(y0, u, "median"), np.median(y[kept], axis=0), rtol=1e-6, atol=1e-7)
    assert three.predict(y0, u, "none").shape == y.shape


def test_a_diverged_seed_is_left_out(model, inputs):
    y0, u = inputs
    second = dataclasses.replace(model, diverged=(True, False))
    np.testing.assert_array_equal(second.predict(y0, u, "mean"), model.predict(y0, u)[1])


def test_encode_decode_step_matrix_are_model_functions(model, inputs):
    y0, u = inputs
    scaled = jnp.asarray(model.scaler.scale(y0), jnp.float32)
    z = model.encode(y0)
    assert z.shape == (2, 5, 12)
    for s in range(2):
        p = jax.tree.map(lambda x: x[s], model.params)
        np.testing.assert_allclose(z[s], model_lib.encode(model.spec, p, scaled), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(model.decode(z)[s], model.scaler.unscale(np.asarray(
            model_lib.decode(model.spec, p, z[s]), np.float64)), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(model.step_matrix(u[:, 3])[s], model_lib.step_matrix(model.spec, p, u[:, 3]),
                                   rtol=1e-6, atol=1e-7)
        np.testing.assert_array_equal(model.A[s], p["A"])
        np.testing.assert_array_equal(model.B[s], p["B"])
    np.testing.assert_array_equal(model.step_matrix(np.zeros(model.input_dim)), model.A)  # Euler: u = 0 gives A
    assert model.step_matrix(u).shape == (2, 5, 40, 12, 12)


def test_predict_is_decode_of_the_latent_rollout(model, inputs):
    y0, u = inputs
    u32 = jnp.asarray(u, jnp.float32)
    zs = jax.vmap(functools.partial(model_lib.latent_rollout, model.spec), in_axes=(0, 0, None))(
        model.params, model.encode(y0), u32)
    np.testing.assert_allclose(model.decode(zs), model.predict(y0, u), rtol=1e-5, atol=1e-6)


def test_the_model_is_a_pytree_through_jit(model, inputs):
    y0, u = inputs
    leaves, treedef = jax.tree.flatten(model)
    assert len(leaves) == len(jax.tree.leaves(model.params)) + 2  # params, scaler low and span
    again = jax.tree.unflatten(treedef, leaves)
    assert isinstance(again, learned.LearnedModel) and again.spec == model.spec and again.diverged == model.diverged
    jitted = jax.jit(lambda m, y0, u: m.predict(y0, u, ensemble="mean"))
    np.testing.assert_allclose(jitted(model, y0, u), model.predict(y0, u, "mean"), rtol=1e-6, atol=1e-7)
    copied = jax.tree.map(lambda x: x, model)  # a model comes back from a tree map
    assert copied.config_json == model.config_json and copied.system == model.system


def test_vmap_over_initial_conditions(model, inputs):
    y0, u = inputs
    y = jax.vmap(model.predict)(y0, u)  # each example is one unbatched IC: (S, K+1, n)
    assert y.shape == (5, 2, 41, model.obs_dim)
    np.testing.assert_allclose(np.moveaxis(np.asarray(y), 0, 1), model.predict(y0, u), rtol=1e-5, atol=1e-6)


def test_grad_of_a_prediction_loss_wrt_inputs(model, inputs):
    y0, u = inputs
    loss = lambda u: jnp.sum(model.predict(y0, u, "mean")[:, -1] ** 2)
    u32 = jnp.asarray(u, jnp.float32)
    g = jax.jit(jax.grad(loss))(u32)
    assert g.shape == u.shape and bool(jnp.all(jnp.isfinite(g))) and float(jnp.abs(g).max()) > 0
    direction = jnp.asarray(np.random.default_rng(1).normal(size=u.shape), jnp.float32)
    eps = 1e-2
    numeric = (loss(u32 + eps * direction) - loss(u32 - eps * direction)) / (2 * eps)
    np.testing.assert_allclose(jnp.vdot(g, direction), numeric, rtol=2e-2)


def test_seed_is_a_one_seed_model(model, inputs):
    y0, u = inputs
    one = model.seed(1)
    assert one.num_seeds == 1 and one.A.shape == (1, 12, 12)
    np.testing.assert_allclose(one.predict(y0, u)[0], model.predict(y0, u)[1], rtol=1e-5, atol=1e-6)
    assert one.diverged == (model.diverged[1],)
    with pytest.raises(ConfigError, match="seed=2") as err:
        model.seed(2)
    _one_line(err)


def test_loading_reads_no_optimiser_state(run_dir, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("loading a model restored the training state")

    monkeypatch.setattr(ckpt_lib.Checkpoints, "restore", refuse)
    model = loading.load_run(run_dir)
    results = loading.read_results(run_dir)
    assert results["config"] == model.config
    np.testing.assert_array_equal(model.span, results["data"]["scaler"]["span"])
    assert {leaf.shape[0] for leaf in jax.tree.leaves(model.params)} == {results["config"]["train"]["seeds"]}


def test_loading_imports_no_training_code(run_dir):
    code = ("import sys; from tcblran_jax import loading; loading.load_run(sys.argv[1]); "
            "bad = {'tcblran_jax.train', 'tcblran_jax.trainer', 'tcblran_jax.run', 'optax'} & set(sys.modules); "
            "assert not bad, bad")
    env = dict(os.environ, PYTHONPATH=REPO)
    proc = subprocess.run([sys.executable, "-c", code, run_dir], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_the_checkpoint_params_are_the_trained_state(run_dir, model):
    ckpts = ckpt_lib.Checkpoints(os.path.join(run_dir, ckpt_lib.CHECKPOINTS))
    state = ckpts._manager.restore(ckpts.latest_epoch())["state"]
    ckpts.close()
    for a, b in zip(jax.tree.leaves(state["params"]), jax.tree.leaves(model.params)):
        np.testing.assert_array_equal(a, b)


def test_inference_run_is_unchanged(run_dir, model, inputs, tmp_path):
    y0, u = inputs
    np.savez(tmp_path / "in.npz", y0=y0, u=u)
    out = inference.run({"run_dir": run_dir, "input": str(tmp_path / "in.npz"), "output": str(tmp_path / "out.npz")})
    assert set(out) == {"y", "y_mean", "y_median", "seeds_in_mean", "warnings"}
    np.testing.assert_array_equal(out["y"], eval_lib.predict(model.spec, model.params, model.scaler, y0, u))
    with jax.enable_x64(True):
        np.testing.assert_array_equal(out["y"], model.predict(y0, u))


@pytest.mark.parametrize("y0_shape, u_shape, match", [
    ((5, 63), (5, 40, 1), "y0 \\(5, 63\\)"),  # wrong channel count
    ((5, 64), (4, 40, 1), "u \\(4, 40, 1\\)"),  # N differs
    ((5, 64), (5, 40, 2), "m=1"),  # wrong input dimension
    ((5, 64), (40, 1), "or y0 \\(n,\\)"),  # ranks that do not belong together
    ((1, 5, 64), (1, 5, 40, 1), "expected y0 \\(N, n=64\\)"),
])
def test_predict_refuses_wrong_shapes(model, y0_shape, u_shape, match):
    with pytest.raises(DataError, match=match) as err:
        model.predict(np.zeros(y0_shape), np.zeros(u_shape))
    _one_line(err)


def test_other_methods_refuse_wrong_shapes(model):
    for call, arg, match in [(model.encode, np.zeros((3, 5)), "n=64"), (model.decode, np.zeros((2, 3, 5)), "N_l=12"),
                             (model.decode, np.zeros((3, 12)), "S=2"), (model.step_matrix, np.zeros((3, 2)), "m=1")]:
        with pytest.raises(DataError, match=match) as err:
            call(arg)
        _one_line(err)


@pytest.mark.parametrize("ensemble", ["max", "Mean", 1])
def test_predict_refuses_an_unknown_ensemble(model, inputs, ensemble):
    with pytest.raises(ConfigError, match="ensemble=") as err:
        model.predict(*inputs, ensemble=ensemble)
    _one_line(err)


def test_a_missing_or_unfinished_run_folder(run_dir, tmp_path):
    with pytest.raises(ConfigError, match="holds no results.json") as err:
        loading.load_run(str(tmp_path / "nowhere"))
    _one_line(err)
    shutil.copy(os.path.join(run_dir, "results.json"), tmp_path / "results.json")
    with pytest.raises(ConfigError, match="has no checkpoint") as err:
        loading.load_run(str(tmp_path))
    _one_line(err)
    assert not (tmp_path / ckpt_lib.CHECKPOINTS).exists()  # loading wrote nothing
    os.makedirs(tmp_path / ckpt_lib.CHECKPOINTS)
    with pytest.raises(ConfigError, match="has no checkpoint"):
        loading.load_run(str(tmp_path))


def test_a_corrupted_checkpoint_or_results_file(run_dir, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    latest = max(int(e) for e in os.listdir(copy / ckpt_lib.CHECKPOINTS) if e.isdigit())
    params_dir = copy / ckpt_lib.CHECKPOINTS / str(latest) / "params"
    victim = next(os.path.join(root, name) for root, _, names in os.walk(params_dir)
                  for name in sorted(names) if os.path.getsize(os.path.join(root, name)) > 0)
    with open(victim, "r+b") as f:
        byte = f.read(1)
        f.seek(0)
        f.write(bytes([byte[0] ^ 0xFF]))
    with pytest.raises(ConfigError, match=f"checkpoint {latest} are unreadable") as err:
        loading.load_run(str(copy))
    _one_line(err)
    results = json.loads((copy / "results.json").read_text())
    del results["diverged"]
    (copy / "results.json").write_text(json.dumps(results))
    with pytest.raises(ConfigError, match="not a readable results file") as err:
        loading.load_run(str(copy))
    _one_line(err)
