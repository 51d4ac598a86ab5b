"""Data: the lift, SNR noise, scaling, training windows, simulated datasets and user trajectory files."""

from __future__ import annotations

import functools
import gc
import re

import jax
import numpy as np
import pytest

from tcblran_jax import episodes as episodes_lib
from tcblran_jax import windows as windows_lib
from tcblran_jax import data as data_lib
from tcblran_jax.data import (DataError, Scaler, add_noise, gaussian_noise, lift_matrix, noise_variance,
                              simulated_dataset)
from tcblran_jax.files import load_trajectory_file, validate_trajectory
from tcblran_jax.windows import block_starts, num_blocks, training_windows
from tcblran_jax.systems import make_system, random_control, simulate


def _smooth_states(num=2200, seed=0):
    """A 2-D oscillating trajectory (a stand-in for a simulated one: no ODE solve needed)."""
    rng = np.random.default_rng(seed)
    t = 0.1 * np.arange(num)
    return np.stack([0.8 * np.cos(1.3 * t) + 0.05 * rng.normal(size=num), -1.0 * np.sin(1.3 * t)], axis=1)


# ------------------------------------------------- lift


def test_lift_has_orthonormal_columns_and_round_trips(key):
    q = lift_matrix(key, 64, 2)
    assert q.shape == (64, 2)
    np.testing.assert_allclose(q.T @ q, np.eye(2), atol=1e-12)
    x = _smooth_states(100)
    y = x @ q.T  # y_k = Q x_k
    assert y.shape == (100, 64)
    np.testing.assert_allclose(y @ q, x, atol=1e-12)  # x = Q^T y
    # norms are preserved by the lift
    np.testing.assert_allclose(np.linalg.norm(y, axis=1), np.linalg.norm(x, axis=1), rtol=1e-12)


def test_lift_depends_on_the_key():
    q0 = lift_matrix(jax.random.key(0), 64, 2)
    q1 = lift_matrix(jax.random.key(1), 64, 2)
    np.testing.assert_array_equal(q0, lift_matrix(jax.random.key(0), 64, 2))
    assert np.max(np.abs(q0 - q1)) > 0.1


# ------------------------------------------------- noise


@pytest.mark.parametrize("snr_db", [20.0, 5.0])
def test_add_noise_hits_the_target_snr(key, snr_db):
    q = lift_matrix(jax.random.key(7), 64, 2)
    y_clean = _smooth_states(2200) @ q.T  # 2200 x 64
    y_noisy = add_noise(key, y_clean, snr_db)
    noise = y_noisy - y_clean
    empirical = 10.0 * np.log10(np.mean(y_clean**2) / np.mean(noise**2))
    assert abs(empirical - snr_db) <= 0.2, f"empirical SNR {empirical:.3f} dB, target {snr_db} dB"
    # the variance is the SPEC's single scalar mean(y^2) / 10^(snr/10) ...
    np.testing.assert_allclose(noise_variance(y_clean, snr_db), np.mean(y_clean**2) / 10 ** (snr_db / 10), rtol=1e-12)
    # ... shared by every channel (not a per-channel SNR): channel variances agree with it
    per_channel = noise.var(axis=0)
    np.testing.assert_allclose(per_channel, noise_variance(y_clean, snr_db), rtol=0.15)
    # zero-mean, uncorrelated in time
    assert abs(noise.mean()) < 0.02 * noise.std()
    lag1 = np.mean(noise[1:] * noise[:-1]) / np.mean(noise**2)
    assert abs(lag1) < 0.02


def test_add_noise_none_is_clean_copy(key):
    y = _smooth_states(50)
    out = add_noise(key, y, None)
    np.testing.assert_array_equal(out, y)
    out[0, 0] = 123.0
    assert y[0, 0] != 123.0


# ------------------------------------------------- scaling


@pytest.mark.parametrize("per_channel", [False, True])
def test_scaler_inverts_and_maps_training_data_to_unit_box(per_channel):
    rng = np.random.default_rng(1)
    y = rng.normal(size=(300, 5)) * np.array([1.0, 3.0, 0.1, 10.0, 2.0]) + np.array([0.0, 5.0, -1.0, 2.0, 0.3])
    s = Scaler.fit(y, per_channel=per_channel)
    ys = s.scale(y)
    np.testing.assert_allclose(s.unscale(ys), y, rtol=0, atol=1e-12)
    z = rng.normal(size=(7, 5)) * 4
    np.testing.assert_allclose(s.scale(s.unscale(z)), z, rtol=0, atol=1e-12)
    assert ys.min() >= -1 - 1e-12 and ys.max() <= 1 + 1e-12
    if per_channel:
        np.testing.assert_allclose(ys.min(axis=0), -1.0, atol=1e-12)
        np.testing.assert_allclose(ys.max(axis=0), 1.0, atol=1e-12)
        assert s.low.shape == (5,)
        np.testing.assert_allclose(s.low, y.min(axis=0), rtol=0, atol=0)
        np.testing.assert_allclose(s.span, y.max(axis=0) - y.min(axis=0), rtol=1e-15)
    else:
        # one scalar minimum and range over all channels
        assert np.ndim(s.low) == 0 and np.ndim(s.span) == 0
        assert s.low == y.min() and s.span == y.max() - y.min()
        np.testing.assert_allclose(ys.min(), -1.0, atol=1e-12)
        np.testing.assert_allclose(ys.max(), 1.0, atol=1e-12)
        # global scaling is one affine map for every channel: it keeps the lift's geometry
        ref = 2.0 * (y - y.min()) / (y.max() - y.min()) - 1.0
        np.testing.assert_allclose(ys, ref, atol=1e-12)
        # not every channel reaches the extremes (it is not per-channel)
        assert np.sum(np.isclose(ys.max(axis=0), 1.0)) == 1


def test_scaler_rejects_constant_data():
    with pytest.raises(DataError):
        Scaler.fit(np.ones((10, 3)))


# ------------------------------------------------- training windows and batches


def _windows_loop(y, u, horizon):
    t, n = y.shape
    m = u.shape[1]
    wy = np.zeros((t, horizon + 1, n))
    wu = np.zeros((t, horizon, m))
    mask = np.zeros((t, horizon + 1), bool)
    for i in range(t):
        for k in range(horizon + 1):
            if i + k < t:
                wy[i, k] = y[i + k]
                mask[i, k] = True
        for k in range(horizon):
            if i + k < t - 1:
                wu[i, k] = u[i + k]
    return wy, wu, mask


@pytest.mark.parametrize("horizon", [1, 3, 9])
def test_training_windows_match_a_plain_loop(horizon):
    rng = np.random.default_rng(2)
    t, n, m = 8, 3, 2
    y = rng.normal(size=(t, n)) + 5.0  # nonzero everywhere: padding zeros are visible
    u = rng.normal(size=(t - 1, m)) + 5.0
    w = training_windows(y, u, horizon)
    wy, wu, mask = _windows_loop(y, u, horizon)
    assert w.y.shape == (t, horizon + 1, n) and w.u.shape == (t, horizon, m) and w.mask.shape == (t, horizon + 1)
    np.testing.assert_array_equal(w.mask, mask)
    np.testing.assert_array_equal(w.y, wy)
    np.testing.assert_array_equal(w.u, wu)
    assert w.mask.dtype == bool


def test_block_starts_are_contiguous_nonoverlapping_batches():
    rng = np.random.default_rng(3)
    n_train, m_batch = 256, 64
    assert num_blocks(n_train, m_batch) == 4
    assert num_blocks(32, 32) == 1
    assert num_blocks(70, 32) == 2  # partial tail dropped
    starts = [block_starts(b, m_batch) for b in range(num_blocks(n_train, m_batch))]
    for b, s in enumerate(starts):
        np.testing.assert_array_equal(s, np.arange(b * m_batch, (b + 1) * m_batch))
    np.testing.assert_array_equal(np.sort(np.concatenate(starts)), np.arange(n_train))
    # a batch taken with block_starts is the M consecutive windows starting at n = b M
    y = rng.normal(size=(n_train, 2))
    u = rng.normal(size=(n_train - 1, 1))
    w = training_windows(y, u, 5)
    batch_y = w.y[block_starts(2, m_batch)]
    for j in range(m_batch):
        n = 2 * m_batch + j
        for k in range(6):
            if n + k < n_train:
                np.testing.assert_array_equal(batch_y[j, k], y[n + k])


# ------------------------------------------------- simulated dataset


DATASET_KW = dict(dt=0.1, num_samples=2200, x0=[0.8, 0.0], u_max=0.15, hold=1, n_train=32, lift_dim=64,
                  num_eval=30, eval_steps=250)


@pytest.fixture(scope="module")
def pendulum_test_dataset():
    return simulated_dataset(make_system("pendulum"), key=jax.random.key(0), snr_db=None, **DATASET_KW)


def test_simulated_dataset_test_ics_are_dataset_tail(pendulum_test_dataset):
    ds = pendulum_test_dataset
    q = ds.state_basis
    assert q.shape == (64, 2)
    np.testing.assert_allclose(q.T @ q, np.eye(2), atol=1e-12)
    assert ds.y_train.shape == (32, 64) and ds.u_train.shape == (31, 1)
    assert ds.eval_y.shape == (30, 250, 64) and ds.eval_u.shape == (30, 249, 1)

    # the full 2200-sample trajectory, simulated independently under the dataset's control signal
    # (the data key is split in 5 and the second part draws the control; checked below through u_train)
    u_full = np.asarray(random_control(jax.random.split(jax.random.key(0), 5)[1], 2199, 1, u_max=0.15), np.float64)
    x_full = simulate(make_system("pendulum"), [0.8, 0.0], u_full, 0.1)
    assert x_full.shape == (2200, 2)
    # this is the dataset's trajectory: its (clean) training window coincides with it
    np.testing.assert_allclose(ds.u_train, u_full[:31], atol=0)
    np.testing.assert_allclose(ds.y_train @ q, x_full[:32], atol=1e-10)
    # the test ICs are the last 30 states of the 2200 samples (far past the 32-sample window)
    ics = ds.eval_y[:, 0] @ q
    np.testing.assert_allclose(ics, x_full[-30:], atol=1e-10)
    # each test trajectory is the clean simulation of its IC under its own input
    for i in (0, 17, 29):
        ref = simulate(make_system("pendulum"), ics[i], ds.eval_u[i], 0.1)
        np.testing.assert_allclose(ds.eval_y[i] @ q, ref, atol=1e-10)
    # fresh inputs per IC, in range
    assert np.all(np.abs(ds.eval_u) <= 0.15)
    assert np.max(np.abs(ds.eval_u[0] - ds.eval_u[1])) > 0.01
    # the scaler was fit on the training window only
    assert ds.scaler.low == ds.y_train.min() and ds.scaler.span == ds.y_train.max() - ds.y_train.min()
    ys = ds.y_train_scaled
    np.testing.assert_allclose([ys.min(), ys.max()], [-1.0, 1.0], atol=1e-12)


def test_simulated_dataset_window_tail_option(pendulum_test_dataset):
    ds = simulated_dataset(make_system("pendulum"), key=jax.random.key(0), snr_db=None, eval_ics="window_tail",
                           **DATASET_KW)
    q = ds.state_basis
    np.testing.assert_allclose(ds.eval_y[:, 0], pendulum_test_dataset.y_train[2:32], atol=1e-10)
    assert ds.eval_y.shape[0] == 30
    np.testing.assert_allclose(ds.eval_y[:, 0] @ q, pendulum_test_dataset.y_train[2:32] @ q, atol=1e-10)


def test_simulated_dataset_validation_split_is_disjoint(pendulum_test_dataset):
    test = pendulum_test_dataset
    val = simulated_dataset(make_system("pendulum"), key=jax.random.key(0), snr_db=None, split="validation",
                            **DATASET_KW)
    assert val.info["split"] == "validation"
    # same training data either way
    np.testing.assert_array_equal(val.y_train, test.y_train)
    q = test.state_basis
    ics_test, ics_val = test.eval_y[:, 0] @ q, val.eval_y[:, 0] @ q
    assert ics_val.shape == ics_test.shape
    dist = np.linalg.norm(ics_val[:, None, :] - ics_test[None, :, :], axis=-1)
    assert dist.min() > 1e-6, "a validation IC coincides with a test IC"
    # and the validation inputs are not the test inputs
    assert np.max(np.abs(val.eval_u - test.eval_u)) > 0.01


def test_simulated_dataset_noise_only_on_training_data():
    clean = simulated_dataset(make_system("pendulum"), key=jax.random.key(0), snr_db=None, **DATASET_KW)
    noisy = simulated_dataset(make_system("pendulum"), key=jax.random.key(0), snr_db=20.0, **DATASET_KW)
    noise = noisy.y_train - clean.y_train
    assert np.std(noise) > 0
    np.testing.assert_array_equal(noisy.eval_y, clean.eval_y)  # test trajectories are clean
    assert noisy.info["noise_variance"] > 0 and clean.info["noise_variance"] == 0.0
    # the noise variance is computed over the full 2200-sample lifted dataset
    u_full = np.asarray(random_control(jax.random.split(jax.random.key(0), 5)[1], 2199, 1, u_max=0.15), np.float64)
    y_full = simulate(make_system("pendulum"), [0.8, 0.0], u_full, 0.1) @ clean.state_basis.T
    np.testing.assert_allclose(noisy.info["noise_variance"], np.mean(y_full**2) / 100.0, rtol=1e-9)
    # scaler statistics come from the noisy training window
    assert noisy.scaler.low == noisy.y_train.min()


@pytest.mark.parametrize("split,signal", [("test", "uniform"), ("validation", "prbs")])
def test_the_datasets_draws_in_one_program_are_the_op_by_op_draws(split, signal):
    """`data.dataset_draws` draws everything in one compiled program: its bits are each draw made
    eagerly from the same keys (the lift, the training noise, the training and evaluation inputs)."""
    kw = dict(DATASET_KW, num_samples=120, n_train=20, num_eval=5, eval_steps=12)
    ds = simulated_dataset(make_system("pendulum"), key=jax.random.key(4), snr_db=20.0, split=split, signal=signal,
                           **kw)
    k_lift, k_u, k_noise, k_eval, k_val = jax.random.split(jax.random.key(4), 5)
    q = lift_matrix(k_lift, 64, 2)
    np.testing.assert_array_equal(ds.state_basis, q)
    control = functools.partial(random_control, input_dim=1, u_max=0.15)
    u_train = control(jax.random.fold_in(k_u, 1), 19, signal=signal) if signal != "uniform" else control(k_u, 119)[:19]
    np.testing.assert_array_equal(ds.u_train, np.asarray(u_train, np.float64))
    x0 = np.asarray([0.8, 0.0])
    u_full = np.asarray(control(k_u, 119), np.float64)
    y_clean = simulate(make_system("pendulum"), x0, u_full, 0.1) @ q.T
    variance = noise_variance(y_clean, 20.0)
    if signal == "uniform":
        np.testing.assert_array_equal(ds.y_train, add_noise(k_noise, y_clean, 20.0)[:20])
    else:
        y_own = simulate(make_system("pendulum"), x0, np.asarray(u_train, np.float64), 0.1) @ q.T
        np.testing.assert_array_equal(ds.y_train, y_own + gaussian_noise(k_noise, (20, 64), variance))
    k_ics = k_eval if split == "test" else jax.random.fold_in(k_val, 1)
    eval_u = np.stack([np.asarray(control(k, 11)) for k in jax.random.split(k_ics, 5)])
    np.testing.assert_array_equal(ds.eval_u, eval_u)


def test_simulated_dataset_rejects_bad_n_train():
    kw = dict(DATASET_KW, n_train=3000)
    with pytest.raises(DataError, match="n_train"):
        simulated_dataset(make_system("pendulum"), key=jax.random.key(0), snr_db=None, **kw)


# ------------------------------------------------- user trajectory files


def _good_arrays(rng=None):
    rng = rng or np.random.default_rng(4)
    y = rng.normal(size=(50, 3))
    u = rng.normal(size=(49, 2))
    test_y = rng.normal(size=(4, 11, 3))
    return {"y": y, "u": u, "dt": np.array(0.1), "test_y0": test_y[:, 0].copy(),
            "test_u": rng.normal(size=(4, 10, 2)), "test_y": test_y}


def _names(msg, name):
    return re.search(rf"(?<![\w.]){re.escape(name)}(?!\w)", msg) is not None


def _with(**changes):
    a = _good_arrays()
    for k, v in changes.items():
        if v is None:
            a.pop(k)
        else:
            a[k] = v
    return a


def _nan_at(name, index):
    a = _good_arrays()[name].copy()
    a[index] = np.nan
    return a


def _inf_at(name, index):
    a = _good_arrays()[name].copy()
    a[index] = -np.inf
    return a


BAD_CASES = {
    "y wrong rank": (dict(y=np.zeros(50)), "y"),
    "u wrong rank": (dict(u=np.zeros((49, 2, 1))), "u"),
    "length mismatch": (dict(u=np.zeros((48, 2))), "u"),
    "y NaN": (dict(y=_nan_at("y", (3, 1))), "y"),
    "u NaN": (dict(u=_nan_at("u", (10, 0))), "u"),
    "y Inf": (dict(y=_inf_at("y", (0, 0))), "y"),
    "u Inf": (dict(u=_inf_at("u", (48, 1))), "u"),
    "test_y NaN": (dict(test_y=_nan_at("test_y", (1, 5, 2))), "test_y"),
    "strings": (dict(y=np.array([["a", "b", "c"]] * 50)), "y"),
    "dt zero": (dict(dt=np.array(0.0)), "dt"),
    "dt negative": (dict(dt=np.array(-0.1)), "dt"),
    "dt not scalar": (dict(dt=np.array([0.1, 0.1])), "dt"),
    "dt string": (dict(dt=np.array("0.1")), "dt"),
    "missing u": (dict(u=None), "u"),
    "missing dt": (dict(dt=None), "dt"),
    "missing y": (dict(y=None), "y"),
    "partial test arrays": (dict(test_u=None, test_y=None), "test_u"),
    "partial test arrays (test_y)": (dict(test_y=None), "test_y"),
    "test_y0 wrong channels": (dict(test_y0=np.zeros((4, 2))), "test_y0"),
    "test_u wrong count": (dict(test_u=np.zeros((5, 10, 2))), "test_u"),
    "test_u wrong inputs": (dict(test_u=np.zeros((4, 10, 1))), "test_u"),
    "test_y wrong length": (dict(test_y=np.zeros((4, 10, 3))), "test_y"),
    "test_u wrong rank": (dict(test_u=np.zeros((4, 10))), "test_u"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_validate_trajectory_rejects_bad_input(case):
    changes, name = BAD_CASES[case]
    with pytest.raises(DataError) as info:
        validate_trajectory(_with(**changes))
    assert _names(str(info.value), name), f"{case}: message {str(info.value)!r} does not name {name!r}"


def test_validate_trajectory_too_few_samples():
    a = _good_arrays()
    with pytest.raises(DataError) as info:
        validate_trajectory({"y": a["y"][:5], "u": a["u"][:4], "dt": a["dt"]}, min_samples=13)
    assert _names(str(info.value), "y")
    validate_trajectory({"y": a["y"][:13], "u": a["u"][:12], "dt": a["dt"]}, min_samples=13)  # just enough


def test_validate_trajectory_good_arrays():
    a = _good_arrays()
    out = validate_trajectory(a)
    assert isinstance(out["dt"], float) and out["dt"] == 0.1
    for k in ("y", "u", "test_y0", "test_u", "test_y"):
        np.testing.assert_array_equal(out[k], a[k])
        assert out[k].dtype == np.float64
    # integer arrays are numbers too
    out = validate_trajectory({"y": np.arange(6).reshape(3, 2), "u": np.ones((2, 1), np.int32), "dt": 1})
    assert out["y"].dtype == np.float64 and out["dt"] == 1.0


def test_load_trajectory_file_round_trip(tmp_path):
    a = _good_arrays()
    path = tmp_path / "traj.npz"
    np.savez(path, **a)
    out = load_trajectory_file(str(path))
    for k in ("y", "u", "test_y0", "test_u", "test_y"):
        np.testing.assert_array_equal(out[k], a[k])
    assert out["dt"] == 0.1
    # and a file without test arrays is fine too
    np.savez(tmp_path / "train_only.npz", y=a["y"], u=a["u"], dt=0.1)
    out = load_trajectory_file(str(tmp_path / "train_only.npz"))
    assert "test_y" not in out


def test_load_trajectory_file_missing_path(tmp_path):
    with pytest.raises(DataError) as info:
        load_trajectory_file(str(tmp_path / "nope.npz"))
    assert "nope.npz" in str(info.value)
    with pytest.raises(DataError) as info:
        load_trajectory_file(str(tmp_path))  # a directory, not a file
    assert str(tmp_path) in str(info.value)
    with pytest.raises(DataError) as info:
        load_trajectory_file("")
    assert "data.path" in str(info.value)


def _write_corrupt(path, kind):
    if kind == "zip_garbage":  # starts like a zip archive but is not one
        path.write_bytes(b"PK\x03\x04 this is not really a zip archive" * 10)
    elif kind == "truncated_npz":
        np.savez(path, **_good_arrays())
        path.write_bytes(path.read_bytes()[:200])
    elif kind == "text":
        path.write_text("y,u,dt\n1,2,3\n")
    elif kind == "empty":
        path.write_bytes(b"")


@pytest.mark.parametrize("kind", ["zip_garbage", "truncated_npz", "text", "empty"])
def test_load_trajectory_file_corrupt_file(tmp_path, kind):
    """A corrupt file is one DataError naming the path (and leaves no file handle open: the
    project turns the ResourceWarning of a leaked handle into an error)."""
    path = tmp_path / f"{kind}.npz"
    _write_corrupt(path, kind)
    with pytest.raises(DataError) as info:
        load_trajectory_file(str(path))
    assert f"{kind}.npz" in str(info.value)
    del info
    gc.collect()  # a leaked handle warns here, in this test, not in a later one


def test_load_trajectory_file_content_errors_name_the_array(tmp_path):
    np.savez(tmp_path / "nan.npz", **_with(u=_nan_at("u", (2, 0))))
    with pytest.raises(DataError) as info:
        load_trajectory_file(str(tmp_path / "nan.npz"))
    assert _names(str(info.value), "u")
    np.savez(tmp_path / "short.npz", **_with(u=np.zeros((40, 2))))
    with pytest.raises(DataError) as info:
        load_trajectory_file(str(tmp_path / "short.npz"))
    assert _names(str(info.value), "u")


def test_file_dataset_uses_the_file(tmp_path, key):
    a = _good_arrays()
    path = tmp_path / "traj.npz"
    np.savez(path, **a)
    ds = episodes_lib.file_dataset(str(path), key=key, n_train=20, snr_db=None)
    np.testing.assert_array_equal(ds.y_train, a["y"][:20])
    np.testing.assert_array_equal(ds.u_train, a["u"][:19])
    np.testing.assert_array_equal(ds.eval_y, a["test_y"])
    np.testing.assert_array_equal(ds.eval_u, a["test_u"])
    np.testing.assert_array_equal(ds.state_basis, np.eye(3))
    assert ds.dt == 0.1
    assert ds.scaler.low == a["y"][:20].min()
    with pytest.raises(DataError):
        episodes_lib.file_dataset(str(path), key=key, n_train=51, snr_db=None)


# ------------------------------------------------- several training trajectories


def test_extra_training_trajectories_leave_the_paper_data_alone(pendulum_test_dataset):
    base = pendulum_test_dataset
    ds = simulated_dataset(make_system("pendulum"), key=jax.random.key(0), snr_db=None, train_trajectories=3,
                           **DATASET_KW)
    np.testing.assert_array_equal(ds.y_train, base.y_train)
    np.testing.assert_array_equal(ds.eval_y, base.eval_y)
    assert base.extra_train == () and len(ds.extra_train) == 2 and ds.info["train_trajectories"] == 3
    q = ds.state_basis
    x_first = base.y_train @ q
    low, high = x_first.min(0), x_first.max(0)
    starts = []
    for y, u in ds.extra_train:
        assert y.shape == (32, 64) and u.shape == (31, 1) and np.all(np.abs(u) <= 0.15)
        x = y @ q
        assert np.all((low <= x[0]) & (x[0] <= high)), "an extra trajectory starts outside the first one's box"
        # each is the simulation of its own initial state under its own input (clean data)
        np.testing.assert_allclose(x, simulate(make_system("pendulum"), x[0], u, 0.1), atol=1e-10)
        starts.append(x[0])
    assert np.linalg.norm(starts[0] - starts[1]) > 1e-3 and np.max(np.abs(ds.extra_train[0][1] - base.u_train)) > 0.01
    # the scaler sees every training trajectory
    all_y = np.concatenate([ds.y_train] + [y for y, _ in ds.extra_train])
    assert ds.scaler.low == all_y.min() and ds.scaler.span == all_y.max() - all_y.min()


def test_extra_trajectories_get_the_first_ones_noise_variance():
    clean = simulated_dataset(make_system("pendulum"), key=jax.random.key(0), snr_db=None, train_trajectories=2,
                              **DATASET_KW)
    noisy = simulated_dataset(make_system("pendulum"), key=jax.random.key(0), snr_db=20.0, train_trajectories=2,
                              **DATASET_KW)
    noise = noisy.extra_train[0][0] - clean.extra_train[0][0]
    assert noise.shape == (32, 64)
    np.testing.assert_allclose(np.var(noise), noisy.info["noise_variance"], rtol=0.1)  # 2048 draws


def test_dataset_windows_never_mix_two_trajectories():
    rng = np.random.default_rng(1)
    trajs = [(rng.normal(size=(10, 2)), rng.normal(size=(9, 1))) for _ in range(2)]
    ds = data_lib.Dataset(y_train=trajs[0][0], u_train=trajs[0][1], scaler=Scaler(np.float64(0.0), np.float64(2.0)),
                          state_basis=np.eye(2), dt=0.1, eval_y=None, eval_u=None, info={}, extra_train=(trajs[1],))
    w = windows_lib.dataset_windows(ds, horizon=3, batch_size=4)
    assert w.y.shape == (16, 4, 2) and w.u.shape == (16, 3, 1)  # 2 whole batches per trajectory; tails dropped
    for t, (y, u) in enumerate(trajs):
        for j in range(8):
            row = 8 * t + j
            for k in range(4):
                inside = j + k < 10
                assert w.mask[row, k] == inside
                if inside:
                    np.testing.assert_array_equal(w.y[row, k], y[j + k] / 1.0 - 1.0)  # scaled: 2 (y - 0) / 2 - 1
                if inside and k < 3 and j + k < 9:
                    np.testing.assert_array_equal(w.u[row, k], u[j + k])
    # one trajectory: the windows of the paper, cut to whole batches
    one = data_lib.Dataset(**{**ds.__dict__, "extra_train": ()})
    ref = training_windows(one.y_train_scaled, one.u_train, 3)
    np.testing.assert_array_equal(windows_lib.dataset_windows(one, 3, 4).y, ref.y[:8])
