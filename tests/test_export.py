"""Exports of a learned model: an `.npz` that NumPy alone runs, and a serialized `jax.export` predict."""

import dataclasses
import functools
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
import scipy.linalg

from tcblran_jax import export, learned, loading
from tcblran_jax import model as model_lib
from tcblran_jax.config import ConfigError
from tcblran_jax.data import DataError, Scaler

CONFIG = {"model": {"reencode_every": None, "hidden": 8}, "train": {"seeds": 3}}


def make_model(discretization="euler", reencode_every=None) -> learned.LearnedModel:
    """Three seeds with sizeable B (the bilinear term shows), two inputs, a per-channel scaler, seed 1 diverged."""
    spec = model_lib.ModelSpec(obs_dim=5, input_dim=2, latent_dim=6, hidden=8, depth=2, b_init_std=0.2,
                               discretization=discretization, dt=0.05)
    params = jax.vmap(functools.partial(model_lib.init_params, spec))(jax.random.split(jax.random.key(3), 3))
    scaler = Scaler(np.array([-1.0, -2.0, 0.5, 0.0, 3.0]), np.array([2.0, 4.0, 1.5, 0.25, 7.0]))
    config = CONFIG | {"model": CONFIG["model"] | {"reencode_every": reencode_every}}
    return loading.from_parts(spec, jax.tree.map(np.asarray, params), scaler, [False, True, False], system="toy",
                              config=config)


@pytest.fixture(scope="module")
def model():
    return make_model()


@pytest.fixture(scope="module")
def inputs(model):
    rng = np.random.default_rng(0)
    y0 = (model.low + model.span * rng.uniform(0.1, 0.9, size=(4, 5))).astype(np.float32)
    return y0, rng.uniform(-1.0, 1.0, size=(4, 20, 2)).astype(np.float32)


def numpy_predict(f, y0, u):
    """The forward pass from the exported arrays alone: tanh MLPs around the bilinear latent step."""
    spec = json.loads(str(f["spec"][()]))
    low, span = f["scaler_low"], f["scaler_span"]

    def mlp(net, s, x):
        layers = spec["layers"][net]
        for i, layer in enumerate(layers):
            x = x @ f[layer + "/kernel"][s].astype(np.float64) + f[layer + "/bias"][s]
            x = np.tanh(x) if i < len(layers) - 1 else x
        return x

    def step(s, z, u_k):
        generator = f["A"][s] + np.einsum("nm,mij->nij", u_k, f["B"][s].astype(np.float64))
        if spec["discretization"] == "expm":
            generator = np.stack([scipy.linalg.expm(g * spec["dt"]) for g in generator])
        return np.einsum("nij,nj->ni", generator, z)

    out = []
    for s in range(spec["num_seeds"]):
        zs = [mlp("encoder", s, 2 * (y0 - low) / span - 1)]
        for k in range(u.shape[1]):
            zs.append(step(s, zs[-1], u[:, k]))
        out.append(mlp("decoder", s, np.stack(zs, axis=1)))
    return (np.stack(out) + 1) * span / 2 + low


def _close(actual, desired):
    np.testing.assert_allclose(actual, desired, rtol=1e-5, atol=1e-5 * np.abs(desired).max())


def _one_line(err) -> None:
    assert "\n" not in str(err.value) and str(err.value)


@pytest.mark.parametrize("discretization", ["euler", "expm"])
def test_numpy_alone_reproduces_predict(discretization, inputs, tmp_path):
    model = make_model(discretization)
    export.export_npz(model, str(tmp_path / "m.npz"))
    with np.load(tmp_path / "m.npz", allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    spec = json.loads(str(arrays["spec"][()]))
    assert spec["activation"] == "tanh" and spec["discretization"] == discretization and spec["dt"] == 0.05
    assert spec["layers"]["encoder"] == ["encoder/dense0", "encoder/dense1", "encoder/dense2"]
    assert arrays["encoder/dense0/kernel"].shape == (3, 5, 8) and arrays["B"].shape == (3, 2, 6, 6)
    np.testing.assert_array_equal(arrays["diverged"], [False, True, False])
    y = numpy_predict(arrays, *inputs)
    assert np.all(np.isfinite(y))
    _close(model.predict(*inputs), y)


def test_load_model_round_trips(model, inputs, tmp_path):
    path = str(tmp_path / "m.npz")
    export.export_npz(model, path)
    again = export.load_model(path)
    assert again.spec == model.spec and again.diverged == model.diverged and again.system == "toy"
    assert again.config == model.config and again.reencode_every is None
    assert jax.tree.structure(again) == jax.tree.structure(model)
    for a, b in zip(jax.tree.leaves(again), jax.tree.leaves(model)):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(again.predict(*inputs, "median"), model.predict(*inputs, "median"))


def test_the_recorded_reencoding_survives_the_export(inputs, tmp_path):
    model = make_model(reencode_every=3)
    export.export_npz(model, str(tmp_path / "m.npz"))
    again = export.load_model(str(tmp_path / "m.npz"))
    assert again.reencode_every == 3
    np.testing.assert_array_equal(again.predict(*inputs), model.predict(*inputs))
    assert not np.allclose(model.predict(*inputs), dataclasses.replace(model, reencode_every=None).predict(*inputs))


CALLER = """
import json, sys
import jax, numpy as np
exported = jax.export.deserialize(bytearray(open(sys.argv[1], "rb").read()))
with np.load(sys.argv[2]) as f:
    out = {f"y{n}": np.asarray(exported.call(f["y0"][:n], f["u"][:n])) for n in (1, 4)}
np.savez(sys.argv[3], **out)
assert not [m for m in sys.modules if m.startswith("tcblran")], "imported tcblran_jax"
"""


def test_a_jax_only_process_calls_the_export(model, inputs, tmp_path):
    y0, u = inputs
    path = str(tmp_path / "predict.jax")
    export.export_jax(model, path, num_steps=20)
    side = json.loads((tmp_path / "predict.jax.json").read_text())
    assert side["inputs"] == {"y0": ["N", 5], "u": ["N", 20, 2]} and side["output"] == [3, "N", 21, 5]
    assert side["output_dtype"] == "float32" and side["diverged"] == [False, True, False]
    np.savez(tmp_path / "in.npz", y0=y0, u=u)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run([sys.executable, "-c", CALLER, path, str(tmp_path / "in.npz"), str(tmp_path / "out.npz")],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    with np.load(tmp_path / "out.npz") as f:
        _close(f["y4"], model.predict(y0, u))
        _close(f["y1"], model.predict(y0[:1], u[:1]))


def test_a_fixed_batch_export(model, inputs, tmp_path):
    path = str(tmp_path / "predict.jax")
    export.export_jax(model, path, num_steps=20, batch=4)
    assert json.loads((tmp_path / "predict.jax.json").read_text())["inputs"]["y0"] == [4, 5]
    with open(path, "rb") as f:
        exported = jax.export.deserialize(bytearray(f.read()))
    _close(exported.call(*inputs), model.predict(*inputs))
    with pytest.raises(Exception):
        exported.call(inputs[0][:2], inputs[1][:2])


def test_the_default_export_takes_any_horizon_at_call_time_and_names_its_platforms(model, inputs, tmp_path):
    y0, u = inputs
    path = str(tmp_path / "predict.jax")
    export.export_jax(model, path, platforms=["cpu", "cuda"])
    side = json.loads((tmp_path / "predict.jax.json").read_text())
    assert side["inputs"]["u"] == ["N", "K", 2] and side["platforms"] == ["cpu", "cuda"]
    with open(path, "rb") as f:
        exported = jax.export.deserialize(bytearray(f.read()))
    for steps in (3, u.shape[1]):  # the horizon is the caller's
        _close(exported.call(y0, u[:, :steps]), model.predict(y0, u[:, :steps]))


def test_the_package_says_its_version_and_ships_its_types():
    import importlib.metadata
    import pathlib

    import tcblran_jax

    assert tcblran_jax.__version__ == importlib.metadata.version("tcblran-jax")
    assert (pathlib.Path(tcblran_jax.__file__).parent / "py.typed").is_file()


@pytest.mark.parametrize("kwargs", [{"num_steps": 0}, {"num_steps": 2.5}, {"num_steps": 5, "batch": 0}])
def test_export_jax_refuses_bad_shapes(model, tmp_path, kwargs):
    with pytest.raises(ConfigError) as err:
        export.export_jax(model, str(tmp_path / "p.jax"), **kwargs)
    _one_line(err)
    assert not (tmp_path / "p.jax").exists()


def test_load_model_refuses_a_missing_or_foreign_file(tmp_path):
    with pytest.raises(DataError, match="no such file") as err:
        export.load_model(str(tmp_path / "none.npz"))
    _one_line(err)
    (tmp_path / "text.npz").write_text("not an archive")
    with pytest.raises(DataError, match="not a readable .npz file") as err:
        export.load_model(str(tmp_path / "text.npz"))
    _one_line(err)
    np.savez(tmp_path / "data.npz", y=np.zeros((3, 2)))
    with pytest.raises(DataError, match="no 'spec' JSON string") as err:
        export.load_model(str(tmp_path / "data.npz"))
    _one_line(err)


@pytest.mark.parametrize("change, match", [
    (lambda a: a.pop("decoder/dense1/bias"), "missing array\\(s\\) \\['decoder/dense1/bias'\\]"),
    (lambda a: a.update(extra=np.zeros(2)), "unknown array\\(s\\) \\['extra'\\]"),
    (lambda a: a.update({"encoder/dense0/kernel": np.zeros((3, 4, 8), np.float32)}),
     "encoder/dense0/kernel: shape \\(3, 4, 8\\), expected \\(3, 5, 8\\)"),
    (lambda a: a.update(diverged=np.zeros(2, bool)), "2 flags for 3 seeds"),
    (lambda a: a.update(spec=np.asarray("{not json")), "not valid JSON"),
    (lambda a: a.update(spec=np.asarray(json.dumps({"format": "other"}))), "spec format 'other'"),
])
def test_load_model_refuses_a_damaged_export(model, tmp_path, change, match):
    arrays = export.npz_arrays(model)
    change(arrays)
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(DataError, match=match) as err:
        export.load_model(str(tmp_path / "bad.npz"))
    _one_line(err)
