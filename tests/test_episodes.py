"""Trajectory files of several episodes: the stacked, numbered and folder forms, windows within an
episode, the scaler, noise and peers over every episode, time vectors, the validation split by
episode, predict inputs, and one-line refusals naming the array and episode."""

from __future__ import annotations

import dataclasses
import functools
import json

import jax
import numpy as np
import pytest

from tcblran_jax import config as config_lib
from tcblran_jax import evaluate as eval_lib
from tcblran_jax import loading
from tcblran_jax import episodes as episodes_lib
from tcblran_jax import files as files_lib
from tcblran_jax import identity as identity_lib
from tcblran_jax import inference
from tcblran_jax import peers
from tcblran_jax import run as run_lib
from tcblran_jax import windows as windows_lib
from tcblran_jax.data import DataError, Scaler, add_noise, gaussian_noise, noise_variance


def _episodes(lengths, n=3, m=2, seed=0):
    rng = np.random.default_rng(seed)
    return [(np.cumsum(rng.normal(size=(t, n)), axis=0), rng.uniform(-1, 1, (t - 1, m))) for t in lengths]


def _numbered(eps, **extra) -> dict:
    arrays = {f"{k}_{i}": a for i, (y, u) in enumerate(eps) for k, a in (("y", y), ("u", u))}
    return arrays | {"dt": 0.1} | extra


def _stacked(eps, **extra) -> dict:
    return {"y": np.stack([y for y, _ in eps]), "u": np.stack([u for _, u in eps]), "dt": 0.1} | extra


def _save(path, arrays):
    np.savez(path, **arrays)
    return str(path)


def _dataset(path, **kw):
    return episodes_lib.file_dataset(str(path), **({"key": jax.random.key(0), "n_train": None, "snr_db": None} | kw))


def _same(a, b):
    assert len(a.train_trajectories) == len(b.train_trajectories)
    for (ya, ua), (yb, ub) in zip(a.train_trajectories, b.train_trajectories):
        np.testing.assert_array_equal(ya, yb)
        np.testing.assert_array_equal(ua, ub)
    np.testing.assert_array_equal(a.scaler.low, b.scaler.low)
    np.testing.assert_array_equal(a.scaler.span, b.scaler.span)
    assert a.dt == b.dt and {**a.info, "path": None} == {**b.info, "path": None}


# ------------------------------------------------- the forms


@pytest.mark.parametrize("snr_db", [None, 20.0])
def test_stacked_numbered_and_folder_forms_give_the_same_dataset(tmp_path, snr_db):
    eps = _episodes([40, 40, 40])
    stacked = _save(tmp_path / "stacked.npz", _stacked(eps))
    numbered = _save(tmp_path / "numbered.npz", _numbered(eps))
    (tmp_path / "dir").mkdir()
    _save(tmp_path / "dir" / "a.npz", {"y": eps[0][0], "u": eps[0][1], "dt": 0.1})  # one trajectory
    _save(tmp_path / "dir" / "b.npz", _stacked(eps[1:]))  # and two stacked episodes
    (tmp_path / "dir" / "notes.txt").write_text("not data")
    kw = {"snr_db": snr_db, "n_train": 30}
    ds = _dataset(stacked, **kw)
    assert len(ds.train_trajectories) == 3 and ds.y_train.shape == (30, 3) and ds.info["episodes"] == 3
    _same(ds, _dataset(numbered, **kw))
    _same(ds, _dataset(tmp_path / "dir", **kw))


def test_a_one_trajectory_file_is_unchanged(tmp_path):
    """The one-trajectory form and one numbered episode give exactly what the file gave before."""
    (y, u), key = _episodes([50])[0], jax.random.key(3)
    single = _save(tmp_path / "one.npz", {"y": y, "u": u, "dt": 0.1})
    ds = _dataset(single, key=key, n_train=20, snr_db=10.0)
    expected = add_noise(key, y, 10.0)[:20]
    np.testing.assert_array_equal(ds.y_train, expected)
    np.testing.assert_array_equal(ds.u_train, u[:19])
    assert ds.extra_train == () and ds.scaler == Scaler.fit(expected)
    assert ds.info["noise_variance"] == noise_variance(y, 10.0)
    _same(ds, _dataset(_save(tmp_path / "numbered.npz", _numbered([(y, u)])), key=key, n_train=20, snr_db=10.0))


def test_windows_never_cross_episodes(tmp_path):
    lengths, horizon, batch = (37, 50, 23), 4, 8
    eps = _episodes(lengths, n=2, m=1)
    for e, (y, _) in enumerate(eps):  # channel 0 says which episode and sample it is
        y[:, 0] = 1000.0 * e + np.arange(len(y))
    ds = _dataset(_save(tmp_path / "e.npz", _numbered(eps)))
    w = windows_lib.dataset_windows(ds, horizon, batch)
    ys, us, masks = [], [], []
    for y, u in ds.train_trajectories:  # the plain loop
        t, scaled = len(y), ds.scaler.scale(y)
        for i in range(t // batch * batch):
            ys.append([scaled[i + k] if i + k < t else np.zeros(2) for k in range(horizon + 1)])
            us.append([u[i + k] if i + k < t - 1 else np.zeros(1) for k in range(horizon)])
            masks.append([i + k < t for k in range(horizon + 1)])
    np.testing.assert_array_equal(w.y, np.array(ys))
    np.testing.assert_array_equal(w.u, np.array(us))
    np.testing.assert_array_equal(w.mask, np.array(masks))
    tags = np.round(ds.scaler.unscale(w.y[..., 0])).astype(int)
    for tag, mask in zip(tags, w.mask):
        inside = tag[mask]
        assert len(set(inside // 1000)) == 1 and np.all(np.diff(inside) == 1)  # one episode, consecutive samples
    cfg = config_lib.to_config({"train": {"batch_size": batch}, "model": {"k_m": horizon, "k_tm": 2}})
    assert run_lib.step_config(cfg, ds).num_blocks == sum(t // batch for t in lengths) == len(w.y) // batch


def test_the_scaler_spans_every_training_episode(tmp_path):
    eps = _episodes([40, 40, 40])
    eps[2][0][5, 1] = 100.0  # inside the first n_train samples of the last episode
    eps[1][0][35, 0] = -100.0  # beyond them: not training data
    path = _save(tmp_path / "e.npz", _stacked(eps))
    ds = _dataset(path, n_train=30)
    first = np.concatenate([y[:30] for y, _ in eps])
    assert ds.scaler.low == first.min() and ds.scaler.span == first.max() - first.min() and first.max() == 100.0
    per_channel = _dataset(path, n_train=30, per_channel_scaling=True)
    np.testing.assert_array_equal(per_channel.scaler.low, first.min(axis=0))
    np.testing.assert_array_equal(per_channel.scaler.span, first.max(axis=0) - first.min(axis=0))


def _linear_episodes(lengths, seed=0):
    """Episodes of `x+ = A x + B u` (states observed), with A and B."""
    rng = np.random.default_rng(seed)
    a = np.array([[0.9, 0.2, 0.0], [-0.1, 0.8, 0.1], [0.05, 0.0, 0.7]])
    b = np.array([[1.0], [0.5], [-0.3]])
    eps = []
    for t in lengths:
        u = rng.uniform(-1, 1, (t - 1, 1))
        x = [rng.normal(size=3)]
        for k in range(t - 1):
            x.append(a @ x[-1] + b @ u[k])
        eps.append((np.array(x), u))
    return eps, a, b


def test_the_peers_are_fitted_on_every_episode(tmp_path, monkeypatch):
    """Two episodes of 4 samples: neither alone determines A and B (3 transitions, 4 unknowns a
    row), both together do; the held-out third episode is then predicted exactly."""
    eps, a, b = _linear_episodes([4, 4, 20])
    ds = _dataset(_save(tmp_path / "lin.npz", _numbered(eps)), split="validation", eval_steps=10)
    exact = functools.partial(peers.fit_dmdc, rank=3, ridge=0.0)
    a_hat, b_hat = peers.dmdc_operators(exact(ds.y_train, ds.u_train, extra=ds.extra_train))
    np.testing.assert_allclose(a_hat, a, atol=1e-9)
    np.testing.assert_allclose(b_hat, b, atol=1e-9)
    alone, _ = peers.dmdc_operators(exact(ds.y_train, ds.u_train))
    assert not np.allclose(alone, a, atol=1e-3)
    monkeypatch.setitem(peers.PEERS, "dmdc", exact)
    scores = eval_lib.evaluate_peers(ds, ["dmdc"])["dmdc"]
    assert scores["summary"]["count"] == 2 and scores["summary"]["max"] < 1e-9


def test_noise_has_one_variance_over_every_episode(tmp_path):
    eps = _episodes([30, 50])
    eps[1] = (10.0 * eps[1][0], eps[1][1])  # a louder episode: the same sensor, one noise level
    key = jax.random.key(5)
    ds = _dataset(_save(tmp_path / "e.npz", _numbered(eps)), key=key, snr_db=15.0)
    variance = noise_variance(np.concatenate([y for y, _ in eps]), 15.0)
    assert ds.info["noise_variance"] == variance
    np.testing.assert_array_equal(ds.y_train, eps[0][0] + gaussian_noise(key, (30, 3), variance))
    noise_1 = gaussian_noise(jax.random.fold_in(key, 1), (50, 3), variance)
    np.testing.assert_array_equal(ds.extra_train[0][0], eps[1][0] + noise_1)


# ------------------------------------------------- time vectors


def test_a_uniform_time_vector_gives_dt(tmp_path):
    eps = _episodes([40, 40])
    t = 7.0 + 0.1 * np.arange(40)
    with_dt = _dataset(_save(tmp_path / "dt.npz", _stacked(eps)))
    arrays = [
        _stacked(eps) | {"t": t},
        _stacked(eps) | {"t": np.stack([t, t + 100.0])},
        {k: v for k, v in _numbered(eps, t_0=t, t_1=t - 3.0).items() if k != "dt"},
    ]
    for i, a in enumerate(arrays):
        a.pop("dt", None)
        ds = _dataset(_save(tmp_path / f"t{i}.npz", a))
        assert ds.dt == pytest.approx(0.1, rel=1e-12)
        np.testing.assert_array_equal(ds.y_train, with_dt.y_train)
    one = _dataset(_save(tmp_path / "one.npz", {"y": eps[0][0], "u": eps[0][1], "t": t}))
    assert one.dt == pytest.approx(0.1, rel=1e-12)


# ------------------------------------------------- the validation split


def test_the_validation_split_holds_out_the_last_episode(tmp_path):
    eps = _episodes([40, 30, 35])
    path = _save(tmp_path / "e.npz", _numbered(eps))
    ds = _dataset(path, split="validation", eval_steps=10, snr_db=20.0)
    assert len(ds.train_trajectories) == 2 and ds.info["held_out"] == "y_2" and ds.info["split"] == "validation"
    y, u = eps[2]
    np.testing.assert_array_equal(ds.eval_y, np.stack([y[0:10], y[10:20], y[20:30]]))  # clean, tail of 5 left out
    np.testing.assert_array_equal(ds.eval_u, np.stack([u[0:9], u[10:19], u[20:29]]))
    test = _dataset(path, snr_db=20.0)
    assert test.eval_y is None and len(test.train_trajectories) == 3
    two = _dataset(_save(tmp_path / "two.npz", _numbered(eps[:2])), snr_db=20.0)  # training: the first two, alike
    _same(ds, dataclasses.replace(two, info=ds.info))
    cfg = config_lib.to_config({"system": {"name": "from_file", "n_train": None},
                                "data": {"path": path, "eval_steps": 10}, "train": {"batch_size": 8}})
    with pytest.raises(config_lib.ConfigError, match="trained on every episode"):
        run_lib.build_dataset(cfg, "validation")
    cfg.data.split = config_lib.Split.validation
    assert run_lib.build_dataset(cfg).eval_y.shape == (3, 10, 3)


def test_end_to_end_on_a_three_episode_file(tmp_path):
    eps = _episodes([40, 40, 40], n=2, m=1)
    rng = np.random.default_rng(9)
    test_y = np.cumsum(rng.normal(size=(3, 11, 2)), axis=1) + 5.0
    path = _save(tmp_path / "three.npz", _stacked(eps, test_y0=test_y[:, 0], test_u=rng.uniform(-1, 1, (3, 10, 1)),
                                                     test_y=test_y))
    cfg = config_lib.to_config({"system": {"name": "from_file", "n_train": None}, "data": {"path": str(path)},
                                "train": {"seeds": 2, "epochs": 5, "batch_size": 8}, "model": {"hidden": 16},
                                "peers": ["dmdc"], "run": {"log_every": 5}})
    results = run_lib.train_and_evaluate(cfg, str(tmp_path / "run"))
    assert results["data"]["episodes"] == 3 and results["data"]["n_train"] == 40
    timing = json.loads((tmp_path / "run" / "timing.json").read_text())
    assert timing["steps_per_epoch"] == 3 * (40 // 8)
    assert len(results["evaluation"]["per_seed"]) == 2 and results["peers"]["dmdc"]["summary"]["count"] == 3
    assert all(np.isfinite(s["mean"]) for s in results["evaluation"]["per_seed"])
    out = inference.run({"run_dir": str(tmp_path / "run"), "input": path, "output": str(tmp_path / "pred.npz")})
    assert out["y"].shape == (2, 3, 40, 2)  # seeds, episodes, each from its first sample under its inputs
    model = loading.load_run(str(tmp_path / "run"))
    stacked = _stacked(eps)
    np.testing.assert_array_equal(out["y"], eval_lib.predict(model.spec, model.params, model.scaler, stacked["y"][:, 0], stacked["u"]))


def test_a_folder_is_fingerprinted_by_its_files(tmp_path):
    folder = tmp_path / "dir"
    folder.mkdir()
    eps = _episodes([20, 20])
    _save(folder / "a.npz", _stacked(eps[:1]))
    _save(folder / "b.npz", _stacked(eps[1:]))
    before = files_lib.file_digest(str(folder))
    assert before == files_lib.file_digest(str(folder)) and len(before) == 64
    (folder / "notes.txt").write_text("ignored")
    assert files_lib.file_digest(str(folder)) == before
    _save(folder / "b.npz", _stacked([(eps[1][0] + 1e-6, eps[1][1])]))
    assert files_lib.file_digest(str(folder)) != before
    single = tmp_path / "a.npz"
    single.write_bytes((folder / "a.npz").read_bytes())
    assert files_lib.file_digest(str(single)) == files_lib.sha256_of(str(single))


# ------------------------------------------------- predict inputs


def test_predict_reads_episode_files(tmp_path):
    eps = _episodes([12, 12, 12])
    y0, u = inference.load_inputs(_save(tmp_path / "s.npz", _stacked(eps)), 3, 2)
    np.testing.assert_array_equal(y0, np.stack([y[0] for y, _ in eps]))
    np.testing.assert_array_equal(u, np.stack([u for _, u in eps]))
    no_dt = {k: v for k, v in _numbered(eps).items() if k != "dt"}  # predict needs no time
    y0n, un = inference.load_inputs(_save(tmp_path / "n.npz", no_dt), 3, 2)
    np.testing.assert_array_equal(y0n, y0)
    np.testing.assert_array_equal(un, u)
    y1, u1 = inference.load_inputs(_save(tmp_path / "one.npz", {"y": eps[0][0], "u": eps[0][1]}), 3, 2)
    assert y1.shape == (1, 3) and u1.shape == (1, 11, 2)
    (tmp_path / "dir").mkdir()
    _save(tmp_path / "dir" / "a.npz", _stacked(eps))
    assert inference.load_inputs(str(tmp_path / "dir"), 3, 2)[1].shape == (3, 11, 2)
    with pytest.raises(DataError, match="predict needs episodes of one length"):
        inference.load_inputs(_save(tmp_path / "r.npz", _numbered(_episodes([12, 9]))), 3, 2)
    with pytest.raises(DataError, match="not both"):
        inference.load_inputs(_save(tmp_path / "both.npz", _stacked(eps) | {"y0": y0}), 3, 2)
    with pytest.raises(DataError, match="differs from the run's dt"):
        inference.load_inputs(str(tmp_path / "s.npz"), 3, 2, dt=0.2)
    with pytest.raises(DataError, match="y: 3 channels, expected 4"):
        inference.load_inputs(str(tmp_path / "s.npz"), 4, 2)


def test_from_file_refuses_more_training_trajectories():
    cfg = config_lib.to_config({"system": {"name": "from_file"}, "data": {"path": "x.npz", "train_trajectories": 2}})
    with pytest.raises(config_lib.ConfigError, match="data.train_trajectories > 1 .* episodes"):
        config_lib.validate(cfg)


# ------------------------------------------------- refusals


def _with_nan(a, where, count=1):
    a = np.array(a, dtype=np.float64)
    a.reshape(-1)[where : where + count] = np.nan
    return a


_E = _episodes([50, 50, 50])
_YS, _US = np.stack([y for y, _ in _E]), np.stack([u for _, u in _E])
_T = 0.1 * np.arange(50)

FILE_CASES = {
    "stacked u length": (_stacked(_E) | {"u": _US[:, :40]}, "u: length 40 per episode must be len(y) - 1 = 49"),
    "stacked u episodes": (_stacked(_E) | {"u": _US[:2]}, "u: 2 episodes, y has 3"),
    "stacked y NaN": (_stacked(_E) | {"y": np.concatenate([_YS[:2], _with_nan(_YS[2:], 7, 3)])},
                      "y: episode 2 contains 3 NaN or Inf value(s)"),
    "stacked u Inf": (_stacked(_E) | {"u": np.where(np.arange(3)[:, None, None] == 1, np.inf, _US)},
                      "u: episode 1 contains 98 NaN or Inf value(s)"),
    "stacked no episodes": (_stacked(_E) | {"y": _YS[:0], "u": _US[:0]}, "y: no episodes"),
    "stacked y strings": (_stacked(_E) | {"y": np.full((3, 50, 3), "a")}, "y: dtype"),
    "numbered u_1 length": (_numbered(_E) | {"u_1": _E[1][1][:40]}, "u_1: length 40 must be len(y_1) - 1 = 49"),
    "numbered channels": (_numbered(_E) | {"y_1": _E[1][0][:, :2]}, "y_0 and y_1 have different channel counts"),
    "numbered inputs": (_numbered(_E) | {"u_2": _E[2][1][:, :1]}, "u_0 and u_2 have different channel counts"),
    "numbered NaN": (_numbered(_E) | {"y_1": _with_nan(_E[1][0], 4, 2)}, "y_1: contains 2 NaN or Inf value(s)"),
    "numbered rank": (_numbered(_E) | {"y_2": _YS}, "y_2: expected rank 2"),
    "numbered gap": ({k: v for k, v in _numbered(_E).items() if not k.endswith("_1")}, "y_1: missing"),
    "numbered no y_0": ({k: v for k, v in _numbered(_E).items() if not k.endswith("_0")}, "y_0: missing"),
    "numbered missing u": ({k: v for k, v in _numbered(_E).items() if k != "u_1"}, "u_1: missing"),
    "numbered extra u": (_numbered(_E) | {"u_3": _E[0][1]}, "u_3: there is no y_3"),
    "numbered without time": ({k: v for k, v in _numbered(_E).items() if k != "dt"}, "missing array(s) ['dt']"),
    "numbered partial t": ({k: v for k, v in _numbered(_E, t_0=_T, t_2=_T).items() if k != "dt"}, "t_1: missing"),
    "numbered t and dt": (_numbered(_E, t_0=_T, t_1=_T, t_2=_T), "dt and t_0"),
    "numbered leading zero": (_numbered(_E) | {"y_01": _E[0][0]}, "unknown array(s) ['y_01']"),
    "numbered unknown": (_numbered(_E) | {"extra": _T}, "unknown array(s) ['extra']"),
    "mixed y and y_0": (_numbered(_E) | {"y": _E[0][0]}, "y and y_0: a file holds y, u"),
    "dt and t": (_stacked(_E) | {"t": _T}, "dt and t: give the sampling step dt or a time vector t"),
    "t non-uniform": ({"y": _E[0][0], "u": _E[0][1], "t": _T ** 1.01}, "t: non-uniform sampling"),
    "t jittered": ({"y": _E[0][0], "u": _E[0][1], "t": _T + np.r_[0.0, 1e-6, np.zeros(48)]}, "t: non-uniform"),
    "t length": ({"y": _E[0][0], "u": _E[0][1], "t": _T[:40]}, "t: shape (40,), expected (50,)"),
    "t decreasing": ({"y": _E[0][0], "u": _E[0][1], "t": -_T}, "t: times must increase"),
    "stacked t row": ({"y": _YS, "u": _US, "t": np.stack([_T, 2 * _T, _T])}, "t: episode 1: sampling step 0.2 differs"),
    "stacked t shape": ({"y": _YS, "u": _US, "t": np.stack([_T, _T])}, "t: shape (2, 50), expected (50,) or (3, 50)"),
    "stacked t non-uniform": ({"y": _YS, "u": _US, "t": np.stack([_T, _T, _T ** 1.01])}, "t: episode 2: non-uniform"),
    "numbered t dt": ({k: v for k, v in _numbered(_E, t_0=_T, t_1=_T * 1.5, t_2=_T).items() if k != "dt"},
                      "t_1: sampling step 0.15 differs from t_0's 0.1"),
    "test arrays channels": (_stacked(_E, test_y0=np.zeros((2, 2)), test_u=np.zeros((2, 5, 2)),
                                      test_y=np.zeros((2, 6, 2))), "test_y0: 2 channels, expected 3"),
}


@pytest.mark.parametrize("case", sorted(FILE_CASES))
def test_a_malformed_file_is_refused_by_name(tmp_path, case):
    arrays, message = FILE_CASES[case]
    with pytest.raises(DataError) as info:
        _dataset(_save(tmp_path / "bad.npz", arrays))
    assert message in str(info.value) and "\n" not in str(info.value), str(info.value)


def _folder(tmp_path, files: dict) -> str:
    folder = tmp_path / "dir"
    folder.mkdir()
    for name, arrays in files.items():
        _save(folder / name, arrays)
    return str(folder)


_TEST = {"test_y0": np.zeros((2, 3)) + 1.0, "test_u": np.zeros((2, 5, 2)), "test_y": np.ones((2, 6, 3))}

DATASET_CASES = {
    "folder channels": (lambda p: _folder(p, {"a.npz": {"y": _E[0][0], "u": _E[0][1], "dt": 0.1},
                                             "b.npz": _stacked([(y[:, :2], u) for y, u in _E])}), {},
                        "a.npz: y and b.npz: y (episode 0) have different channel counts (3 and 2)"),
    "folder inputs": (lambda p: _folder(p, {"a.npz": _stacked(_E), "b.npz": _numbered([(_E[0][0], _E[0][1][:, :1])])}),
                      {}, "a.npz: u (episode 0) and b.npz: u_0 have different channel counts (2 and 1)"),
    "folder bad file": (lambda p: _folder(p, {"a.npz": _stacked(_E), "b.npz": _numbered(_E) | {"u_1": _E[1][1][:40]}}),
                        {}, "b.npz: u_1: length 40 must be len(y_1) - 1 = 49"),
    "folder dt": (lambda p: _folder(p, {"a.npz": _stacked(_E), "b.npz": _stacked(_E) | {"dt": 0.2}}), {},
                  "b.npz: dt: sampling step 0.2 differs from a.npz: dt's 0.1"),
    "folder two test sets": (lambda p: _folder(p, {"a.npz": _stacked(_E) | _TEST, "b.npz": _stacked(_E) | _TEST}), {},
                             "b.npz: test arrays: a.npz has them already"),
    "folder empty": (lambda p: _folder(p, {}), {}, "a folder without .npz files"),
    "n_train beyond an episode": (lambda p: _save(p / "e.npz", _numbered(_episodes([50, 25]))), {"n_train": 30},
                                  "y_1: 25 samples, fewer than the training window n_train=30"),
    "episode shorter than the window": (lambda p: _save(p / "e.npz", _numbered(_episodes([50, 5]))),
                                        {"min_samples": 13}, "y_1: 5 samples, the training window needs at least 13"),
    "stacked shorter than the window": (lambda p: _save(p / "e.npz", _stacked(_episodes([5, 5]))), {"min_samples": 13},
                                        "y: 5 samples per episode, the training window needs at least 13"),
    "validation with one episode": (lambda p: _save(p / "e.npz", _stacked(_E[:1])), {"split": "validation"},
                                    "data.split=validation holds out the last episode"),
    "held-out episode too short": (lambda p: _save(p / "e.npz", _stacked(_E)),
                                   {"split": "validation", "eval_steps": 60},
                                   "y (episode 2): 50 samples, fewer than data.eval_steps=60"),
}


def _corrupt_folder(tmp_path):
    folder = _folder(tmp_path, {"a.npz": _stacked(_E)})
    (tmp_path / "dir" / "b.npz").write_bytes(b"junk")
    return folder


DATASET_CASES["folder corrupt"] = (_corrupt_folder, {}, "b.npz: data.path=")


@pytest.mark.parametrize("case", sorted(DATASET_CASES))
def test_a_malformed_folder_or_episode_is_refused_by_name(tmp_path, case):
    make, kw, message = DATASET_CASES[case]
    with pytest.raises(DataError) as info:
        _dataset(make(tmp_path), **kw)
    assert message in str(info.value) and "\n" not in str(info.value), str(info.value)


def test_a_file_without_test_arrays_is_evaluated_on_its_last_episode_and_config_yaml_records_the_file(tmp_path,
                                                                                                      caplog):
    eps = _episodes([40, 40, 30], n=2, m=1)
    path = _save(tmp_path / "no_test.npz", _numbered(eps, dt=0.05))  # episodes of two lengths
    cfg = config_lib.to_config({"system": {"name": "from_file", "n_train": None}, "data": {"path": str(path)},
                                "train": {"seeds": 1, "epochs": 2, "batch_size": 8}, "model": {"hidden": 8},
                                "peers": [], "run": {"log_every": 2}})
    with caplog.at_level("INFO", logger="tcblran_jax"):
        results = run_lib.train_and_evaluate(cfg, str(tmp_path / "run"))
    assert "its last episode (y_2) is held out" in caplog.text and "evaluated whole" in caplog.text
    assert results["config"]["data"]["split"] == "validation" and results["config"]["data"]["eval_steps"] == 30
    assert results["data"]["episodes"] == 2 and results["data"]["held_out"] == "y_2"
    per_ic = results["evaluation"]["per_seed"][0]["per_ic"]
    assert len(per_ic) == 1  # the held-out episode, whole: one segment of its 30 samples
    import yaml

    system = yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())["system"]
    assert system == {"name": "from_file", "n_train": None, "dt": 0.05, "episodes": 2, "obs_dim": 2, "input_dim": 1}
    again, _ = run_lib.file_evaluation(config_lib.validate(cfg))  # the same command is the same run (resumable)
    assert identity_lib.fingerprint(again, identity_lib.data_digest(again)) == results["fingerprint"]
