"""Reliability: kill and resume, damaged checkpoints, bad input refused clearly, malformed arrays."""

import json
import os
import random
import shutil
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from tcblran_jax.checkpoint import Checkpoints
from tcblran_jax.data import DataError
from tcblran_jax.files import validate_trajectory

from tests.helpers import SMALL, cli, popen

RUN = "experiments.run"


def _latest_params(run_dir):
    ckpts = Checkpoints(os.path.join(run_dir, "checkpoints"))
    epoch = ckpts.latest_epoch()
    mgr = ckpts._manager
    state = mgr.restore(epoch)["state"]
    ckpts.close()
    return epoch, state


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    """An uninterrupted run every fault test compares against."""
    out = tmp_path_factory.mktemp("ref")
    args = [*SMALL, "train.epochs=120", f"hydra.run.dir={out}"]
    proc = cli(RUN, *args)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return out, args[:-1]


def _assert_same_run(a, b):
    for name in ("results.json", "metrics.jsonl"):
        with open(a / name, "rb") as fa, open(b / name, "rb") as fb:
            assert fa.read() == fb.read(), f"{name} differs"
    ea, sa = _latest_params(a)
    eb, sb = _latest_params(b)
    assert ea == eb
    flat_a, flat_b = _flatten(sa), _flatten(sb)
    assert flat_a.keys() == flat_b.keys()
    for k in flat_a:
        np.testing.assert_array_equal(flat_a[k], flat_b[k], err_msg=k)


def _flatten(tree, prefix=""):
    if isinstance(tree, dict):
        out = {}
        for k, v in tree.items():
            out |= _flatten(v, f"{prefix}/{k}")
        return out
    if isinstance(tree, (list, tuple)):
        out = {}
        for i, v in enumerate(tree):
            out |= _flatten(v, f"{prefix}/{i}")
        return out
    return {prefix: np.asarray(tree)}


def test_kill_at_a_random_point_then_resume_is_bit_identical(reference_run, tmp_path):
    ref, args = reference_run
    out = tmp_path / "killed"
    seed = int(time.time() * 1000) % 100000
    delay = random.Random(seed).uniform(0.0, 1.5)
    proc = popen(RUN, *args, f"hydra.run.dir={out}")
    deadline = time.time() + 240
    while not (out / "checkpoints").is_dir() or not os.listdir(out / "checkpoints"):
        assert proc.poll() is None, "the run ended before its first checkpoint"
        assert time.time() < deadline
        time.sleep(0.02)
    time.sleep(delay)
    proc.kill()
    proc.wait()
    resumed = cli(RUN, *args, f"hydra.run.dir={out}", "run.resume=true")
    assert resumed.returncode == 0, f"kill delay {delay:.3f}s (seed {seed}): {resumed.stderr[-2000:]}"
    _assert_same_run(ref, out)


def test_truncated_and_corrupted_latest_checkpoint_falls_back(reference_run, tmp_path):
    ref, args = reference_run
    out = tmp_path / "damaged"
    shutil.copytree(ref, out)
    os.remove(out / "results.json")
    epochs = sorted(int(e) for e in os.listdir(out / "checkpoints") if e.isdigit())
    latest = out / "checkpoints" / str(epochs[-1])
    for root, _, files in os.walk(latest / "state"):
        for f in files:
            path = os.path.join(root, f)
            with open(path, "r+b") as fh:  # truncate every data file of the newest checkpoint
                fh.truncate(max(os.path.getsize(path) // 3, 0))
    os.makedirs(out / "checkpoints" / "garbage.orbax-checkpoint-tmp-1")  # a half-written save
    resumed = cli(RUN, *args, f"hydra.run.dir={out}", "run.resume=true")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "unreadable" in resumed.stderr + resumed.stdout
    with open(ref / "results.json") as a, open(out / "results.json") as b:
        assert json.load(a) == json.load(b)


@pytest.mark.slow  # a subprocess run: CI time
def test_no_readable_checkpoint_is_a_clear_error(reference_run, tmp_path):
    ref, args = reference_run
    out = tmp_path / "all_damaged"
    shutil.copytree(ref, out)
    for epoch in os.listdir(out / "checkpoints"):
        for root, _, files in os.walk(out / "checkpoints" / epoch / "state"):
            for f in files:
                with open(os.path.join(root, f), "wb") as fh:
                    fh.write(b"\0garbage")
    proc = cli(RUN, *args, f"hydra.run.dir={out}", "run.resume=true")
    assert proc.returncode == 2
    assert "no readable checkpoint" in proc.stderr


def test_existing_checkpoints_without_resume_are_refused(reference_run):
    ref, args = reference_run
    proc = cli(RUN, *args, f"hydra.run.dir={ref}")
    assert proc.returncode == 2 and "run.resume=true" in proc.stderr


@pytest.mark.parametrize(
    "override, needle",
    [
        (["system=nope"], "system"),
        (["model.k_m=40"], "model.k_m"),
        pytest.param(["train.decay_epochs=[100,30]"], "train.decay_epochs", marks=pytest.mark.slow),
        pytest.param(["noise.snr_db=loud"], "snr_db", marks=pytest.mark.slow),
        pytest.param(["system=from_file"], "data.path", marks=pytest.mark.slow),
        (["train.no_such_key=1"], "no_such_key"),
        (["model.k_m=abc"], "model.k_m=abc: Value 'abc' of type 'str' could not be converted to Integer"),
        (["train.epochs=["], "no viable alternative at input '['"),
    ],
)
def test_bad_config_is_one_line_and_exit_2_before_compute(override, needle, tmp_path):
    out = tmp_path / "run"
    proc = cli(RUN, *override, f"hydra.run.dir={out}", timeout=120)
    assert proc.returncode == 2  # Hydra's own refusals too (a type, a key, a group option), not its exit 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], proc.stderr
    assert not (out / "results.json").exists() and not (out / "checkpoints").exists()


@pytest.mark.parametrize(
    "arrays, needle",
    [
        ({"y": np.zeros((50, 3, 1)), "u": np.zeros((49, 1)), "dt": 0.1}, "y: expected rank 2"),
        ({"y": np.zeros((50, 3)), "u": np.zeros((40, 1)), "dt": 0.1}, "u: length 40"),
        pytest.param({"y": np.full((50, 3), np.nan), "u": np.zeros((49, 1)), "dt": 0.1}, "y: contains",
                     marks=pytest.mark.slow),
        pytest.param({"y": np.zeros((5, 3)), "u": np.zeros((4, 1)), "dt": 0.1}, "y: 5 samples", marks=pytest.mark.slow),
        ({"y": np.random.default_rng(0).normal(size=(20, 3)), "u": np.zeros((19, 1)), "dt": 0.1},
         "train.batch_size=32 exceeds the 20 training samples of the data"),
    ],
)
def test_bad_data_file_from_the_cli(arrays, needle, tmp_path):
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    out = tmp_path / "run"
    proc = cli(RUN, "system=from_file", f"data.path={path}", f"hydra.run.dir={out}", timeout=120)
    assert proc.returncode == 2
    assert needle in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not (out / "results.json").exists()


_shapes = hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=6)
_floats = st.floats(width=32) | st.sampled_from([np.nan, np.inf, -np.inf, 0.0, 1.0])
_arrays = st.one_of(
    hnp.arrays(st.sampled_from([np.float64, np.float32]), _shapes, elements=_floats),
    hnp.arrays(np.int32, _shapes, elements=st.integers(-5, 5)),
    hnp.arrays(np.dtype("U3"), _shapes),
    hnp.arrays(np.bool_, _shapes),
)


def _named_array(message: str) -> bool:
    head = message.split(":")[0]
    return head in {"y", "u", "dt"} or head.startswith("y and u")


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(y=_arrays, u=_arrays, dt=st.one_of(_arrays, st.floats(allow_nan=True, allow_infinity=True)))
def test_random_arrays_are_accepted_valid_or_refused_by_name(y, u, dt):
    try:
        out = validate_trajectory({"y": y, "u": u, "dt": dt})
    except DataError as err:
        assert _named_array(str(err)), str(err)
        return
    assert out["y"].ndim == 2 and out["u"].ndim == 2 and out["y"].shape[1] >= 1 and out["u"].shape[1] >= 1
    assert out["u"].shape[0] == out["y"].shape[0] - 1 and out["y"].shape[0] >= 2
    assert np.all(np.isfinite(out["y"])) and np.all(np.isfinite(out["u"]))
    assert np.isfinite(out["dt"]) and out["dt"] > 0


@pytest.mark.slow  # a subprocess run: CI time
def test_rerunning_a_finished_run_keeps_its_training_time(reference_run, tmp_path):
    ref, args = reference_run
    out = tmp_path / "rerun"
    shutil.copytree(ref, out)
    before = json.loads((out / "timing.json").read_text())
    os.remove(out / "timing.json")  # the seconds must come from the checkpoint itself
    proc = cli(RUN, *args, f"hydra.run.dir={out}", "run.resume=true")
    assert proc.returncode == 0, proc.stderr[-2000:]
    after = json.loads((out / "timing.json").read_text())
    assert before["train_s"] > 0 and after["resumed_at_epoch"] == 120
    for k in ("train_s", "compile_s"):
        assert after[k] == pytest.approx(before[k], rel=1e-9), k
    _assert_same_run(ref, out)


def test_read_json_is_empty_for_a_missing_or_torn_file(tmp_path):
    from tcblran_jax.checkpoint import read_json, write_json_atomic

    write_json_atomic(str(tmp_path / "ok.json"), {"train_s": 1.5})
    (tmp_path / "torn.json").write_text('{"train_s": 1.')
    assert read_json(str(tmp_path / "ok.json")) == {"train_s": 1.5}
    assert read_json(str(tmp_path / "torn.json")) == {} and read_json(str(tmp_path / "missing.json")) == {}
