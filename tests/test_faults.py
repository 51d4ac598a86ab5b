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


@pytest.mark.slow  # CI's budget; test_truncated_and_corrupted_latest_checkpoint_falls_back resumes by default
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
        pytest.param(["model.k_m=40"], "model.k_m", marks=pytest.mark.slow),
        pytest.param(["train.decay_epochs=[100,30]"], "train.decay_epochs", marks=pytest.mark.slow),
        pytest.param(["noise.snr_db=loud"], "snr_db", marks=pytest.mark.slow),
        pytest.param(["system=from_file"], "data.path", marks=pytest.mark.slow),
        (["train.no_such_key=1"], "no_such_key"),
        (["model.k_m=abc"], "model.k_m=abc: Value 'abc' of type 'str' could not be converted to Integer"),
        pytest.param(["train.epochs=["], "no viable alternative at input '['", marks=pytest.mark.slow),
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
        pytest.param({"y": np.zeros((50, 3)), "u": np.zeros((40, 1)), "dt": 0.1}, "u: length 40",
                     marks=pytest.mark.slow),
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
    from tcblran_jax.atomic import read_json, write_json_atomic

    write_json_atomic(str(tmp_path / "ok.json"), {"train_s": 1.5})
    (tmp_path / "torn.json").write_text('{"train_s": 1.')
    assert read_json(str(tmp_path / "ok.json")) == {"train_s": 1.5}
    assert read_json(str(tmp_path / "torn.json")) == {} and read_json(str(tmp_path / "missing.json")) == {}


# issue 28, classes 7, 9 and 10: runs that cannot finish end in one line, and leave nothing behind
TINY = {"train": {"seeds": 2, "epochs": 30}, "model": {"hidden": 16},
        "run": {"log_every": 5, "checkpoint_every": 100, "checkpoint_min_s": 0}}


def _tiny(**sections):
    from tcblran_jax import config as config_lib

    merged = {k: TINY.get(k, {}) | sections.get(k, {}) for k in TINY.keys() | sections.keys()}
    return config_lib.to_config(merged | {"peers": ["dmdc"]})


def _exit_of(error: BaseException, capsys) -> tuple[int, str]:
    """The exit status and stderr of the command-line wrapper around a command raising `error`."""
    from tcblran_jax.cli import refuse_bad_input

    def command():
        raise error

    with pytest.raises(SystemExit) as exit_info:
        refuse_bad_input(command)()
    return exit_info.value.code, capsys.readouterr().err


def test_28_07_a_run_whose_every_seed_diverged_fails_in_one_line_and_keeps_its_files(tmp_path, capsys):
    from tcblran_jax import failures
    from tcblran_jax import run as run_lib

    cfg = _tiny(train={"lr": 1000.0, "grad_clip": 1000.0, "epochs": 5})
    with pytest.raises(failures.RunFailed, match=r"every seed diverged in training \(seed 0 at epoch \d+, seed 1 at "
                                                 r"epoch \d+\): .*lower train.lr") as failed:
        run_lib.train_and_evaluate(cfg, str(tmp_path))
    assert {"results.json", "metrics.jsonl", "checkpoints"} <= set(os.listdir(tmp_path))  # kept for inspection
    status, err = _exit_of(failed.value, capsys)
    assert status == 1 and err.startswith("error: every seed diverged") and len(err.strip().splitlines()) == 1


def test_28_09_ctrl_c_during_training_checkpoints_the_epoch_and_stops_in_one_line(tmp_path, monkeypatch, capsys):
    import signal

    from tcblran_jax import failures
    from tcblran_jax import run as run_lib
    from tcblran_jax import trainer as trainer_lib

    log_chunk = trainer_lib.log_chunk

    def interrupted_at_10(epoch, *args):  # Ctrl-C while epoch 10's progress line is written
        log_chunk(epoch, *args)
        if epoch == 10:
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(trainer_lib, "log_chunk", interrupted_at_10)
    with pytest.raises(failures.Stopped) as stopped:
        run_lib.train_and_evaluate(_tiny(), str(tmp_path))
    assert str(stopped.value) == "stopped by SIGINT at epoch 10 of 30 (checkpoint written); resume with run.resume=true"
    ckpts = Checkpoints(str(tmp_path / "checkpoints"), read_only=True)
    assert ckpts.all_epochs() == [10] and not (tmp_path / "results.json").exists()  # checkpoint_every=100: the stop's own
    ckpts.close()
    assert _exit_of(stopped.value, capsys)[0] == 130
    status, err = _exit_of(KeyboardInterrupt(), capsys)  # outside the training loop
    assert status == 130 and err.startswith("error: stopped by SIGINT before it finished") and err.count("\n") == 1


@pytest.mark.slow  # a subprocess run and its resume: ~25 s
def test_28_09_sigterm_checkpoints_then_exits_143_in_one_line_and_resumes_bit_identical(reference_run, tmp_path):
    import signal

    ref, args = reference_run
    out = tmp_path / "terminated"
    proc = popen(RUN, *args, f"hydra.run.dir={out}")
    deadline = time.time() + 240
    while not (out / "metrics.jsonl").exists():
        assert proc.poll() is None and time.time() < deadline
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait() == 143
    resumed = cli(RUN, *args, f"hydra.run.dir={out}", "run.resume=true")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    _assert_same_run(ref, out)


def test_28_09_sigterm_from_the_command_line_is_one_line_and_exit_143(tmp_path):
    import subprocess
    import sys

    code = ("import os, signal, time\nfrom tcblran_jax.cli import refuse_bad_input\n"
            "@refuse_bad_input\ndef command():\n    os.kill(os.getpid(), signal.SIGTERM)\n    time.sleep(30)\ncommand()\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 143 and proc.stderr.startswith("error: stopped by SIGTERM") and proc.stderr.count("\n") == 1


def test_28_09_a_file_size_limit_on_a_checkpoint_or_a_result_file_is_one_line_and_leaves_no_temporary(tmp_path,
                                                                                                     capsys):
    import resource

    from tcblran_jax import atomic, failures

    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    ckpts = Checkpoints(str(tmp_path / "checkpoints"))
    resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, hard))  # Python ignores SIGXFSZ: writes fail with EFBIG
    try:
        with pytest.raises(failures.WriteFailed, match=r"cannot write .*results.json: File too large; free space"):
            atomic.write_json_atomic(str(tmp_path / "results.json"), {"y": list(range(10_000))})
        ckpts.save(1, {"w": np.random.default_rng(0).normal(size=20_000)}, {"epoch": 1})
        with pytest.raises(failures.WriteFailed, match=r"cannot write a checkpoint in .*checkpoints: File too large") as err:
            ckpts.wait()
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        ckpts.close()
    assert os.listdir(tmp_path) == ["checkpoints"]  # no result file, no temporary beside it
    status, text = _exit_of(err.value, capsys)
    assert status == 1 and text.count("\n") == 1 and "resumes with run.resume=true" in text


def test_28_09_a_metrics_row_that_is_not_one_is_dropped_on_resume_with_a_warning(tmp_path, caplog):
    from tcblran_jax.trainer import read_metrics

    path = tmp_path / "metrics.jsonl"
    path.write_text('{"epoch": 0, "loss": [1]}\n{"epoch": "x"}\n[1, 2]\n{"epoch": true}\n{"epoch": 2, "loss": [3]}\n{"epo')
    assert read_metrics(str(path), 3) == [{"epoch": 0, "loss": [1]}, {"epoch": 2, "loss": [3]}]
    assert [r.getMessage().split(": ", 1)[1][:7] for r in caplog.records] == ["line 2 ", "line 3 ", "line 4 "]


def test_28_10_a_killed_writers_temporary_file_is_removed_by_the_next_write(tmp_path):
    import subprocess
    import sys

    from tcblran_jax import atomic

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    host = atomic._host()
    stale, live, other = (tmp_path / f".tmp-{dead.pid}@{host}-abcout.npz", tmp_path / f".tmp-{os.getpid()}@{host}-abcout.npz",
                          tmp_path / f".tmp-{dead.pid}@{host}-abcother.npz")
    for path in (stale, live, other):
        path.write_bytes(b"partial")
    atomic.write_bytes_atomic(str(tmp_path / "out.npz"), b"whole")
    assert sorted(os.listdir(tmp_path)) == sorted([live.name, other.name, "out.npz"])
    assert (tmp_path / "out.npz").read_bytes() == b"whole"


# issue 28: sizes, values read from a run or an export, minor
def _never(what: str):
    """A stand-in for `what` that fails the test if it is ever called."""
    def called(*args, **kwargs):
        raise AssertionError(f"{what} ran before the refusal")

    return called


def _sized_config(**sections):
    from tcblran_jax import config as config_lib

    base = {"train": {"seeds": 2, "epochs": 10}, "model": {"hidden": 16}}
    return config_lib.to_config({k: base.get(k, {}) | sections.get(k, {}) for k in base.keys() | sections.keys()}
                                | {"peers": ["dmdc"]})


def _copied_run(reference_run, tmp_path, edit=None):
    """A copy of the reference run folder, its results.json changed by `edit(results)`."""
    run = tmp_path / "run"
    shutil.copytree(reference_run[0], run)
    if edit is not None:
        results = json.loads((run / "results.json").read_text())
        edit(results)
        (run / "results.json").write_text(json.dumps(results))
    return run


@pytest.fixture(scope="module")
def reference_model(reference_run):
    from tcblran_jax import loading

    return loading.load_run(str(reference_run[0]))


def _export_arrays(model, spec=None, **arrays):
    """The model's export arrays, with `spec` entries and `arrays` replaced."""
    from tcblran_jax import export

    out = export.npz_arrays(model)
    record = json.loads(str(out["spec"][()])) | (spec or {})
    return out | {"spec": np.asarray(json.dumps(record))} | arrays


@pytest.mark.parametrize("sections, needle", [
    ({"model": {"hidden": 1_000_000}}, "networks (model.hidden=1000000"),
    ({"model": {"depth": 100_000}}, "model.depth=100000 exceeds the limit of 64 hidden layers"),
    ({"model": {"latent_dim": 100_000}}, "model.latent_dim=100000 exceeds the limit of 4096"),
    ({"data": {"eval_steps": 100_000_000}}, "data.eval_steps=100000000 exceeds the limit of 10000000"),
    ({"system": {"num_samples": 1_000_000_000}}, "system.num_samples=1000000000 exceeds the limit"),
    ({"model": {"hidden": 4000}}, "over the budget of 954 MiB (TCBLRAN_MEMORY_BYTES=1e9): the weights and AdamW"),
    ({"data": {"eval_steps": 200_000}}, "the evaluation set and its predictions (train.seeds=2 x data.num_eval=30 x "
                                        "data.eval_steps=200000"),
])
def test_28_06_sizes_beyond_a_limit_or_the_memory_budget_are_refused_before_anything_runs(sections, needle, tmp_path,
                                                                                         monkeypatch):
    from tcblran_jax import run as run_lib
    from tcblran_jax import systems as systems_lib
    from tcblran_jax.config import ConfigError

    monkeypatch.setenv("TCBLRAN_MEMORY_BYTES", "1e9")  # sizes that fit this machine, but not the budget, are refused
    monkeypatch.setattr(systems_lib, "simulate", _never("the simulator"))
    start = time.perf_counter()
    with pytest.raises(ConfigError) as err:
        run_lib.train_and_evaluate(_sized_config(**sections), str(tmp_path / "run"))
    assert needle in str(err.value) and "\n" not in str(err.value)
    assert time.perf_counter() - start < 1 and not (tmp_path / "run").exists()


def test_28_06_the_memory_budget_is_the_physical_memory_unless_overridden(monkeypatch):
    from tcblran_jax import limits
    from tcblran_jax.config import ConfigError

    monkeypatch.delenv(limits.MEMORY_ENV, raising=False)
    assert limits.memory_budget(ConfigError)[0] == os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    monkeypatch.setenv(limits.MEMORY_ENV, "2e9")
    assert limits.memory_budget(ConfigError) == (2_000_000_000, "TCBLRAN_MEMORY_BYTES=2e9")
    for bad in ("lots", "0", "-5", "nan"):
        monkeypatch.setenv(limits.MEMORY_ENV, bad)
        with pytest.raises(ConfigError, match=f"TCBLRAN_MEMORY_BYTES='{bad}' must be a positive number of bytes"):
            limits.memory_budget(ConfigError)


@pytest.mark.parametrize("spec, needle", [
    ({"depth": 1_000_000}, "depth=1000000 exceeds the limit of 64 hidden layers"),
    ({"latent_dim": 100_000}, "latent_dim=100000 exceeds the limit of 4096"),
    ({"hidden": 1_000_000}, "loading this model needs at least"),
    ({"num_seeds": 1_000_000_000}, "1000000000 seeds of"),
    ({"num_seeds": 2.5}, "num_seeds=2.5 must be an int >= 1"),
])
def test_28_06_an_export_too_large_to_load_is_refused_before_its_shapes_are_traced(reference_model, spec, needle,
                                                                                  tmp_path, monkeypatch):
    from tcblran_jax import export

    np.savez(tmp_path / "model.npz", **_export_arrays(reference_model, spec))
    monkeypatch.setattr(export, "abstract_params", _never("jax.eval_shape of the spec"))
    with pytest.raises(DataError, match=needle) as err:
        export.load_model(str(tmp_path / "model.npz"))
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("section, key, value, needle", [
    ("model", "depth", 1_000_000, "depth=1000000 exceeds the limit of 64"),
    ("train", "seeds", 1_000_000_000, "loading this model needs at least .* 1000000000 seeds"),
])
def test_28_06_a_run_folder_too_large_to_load_is_refused_before_its_checkpoint_is_read(reference_run, section, key,
                                                                                      value, needle, tmp_path,
                                                                                      monkeypatch):
    from tcblran_jax import loading

    where = (lambda r: r["model"]) if section == "model" else (lambda r: r["config"][section])  # the spec: its record
    run = _copied_run(reference_run, tmp_path, lambda r: where(r).update({key: value}))
    monkeypatch.setattr(loading, "restore_params", _never("the checkpoint's restore"))
    with pytest.raises(DataError, match=needle) as err:
        loading.load_run(str(run))
    assert str(err.value).startswith(str(run / "results.json")) and "\n" not in str(err.value)


def test_28_06_mpc_refuses_a_horizon_beyond_the_limit_and_a_batch_beyond_the_budget(monkeypatch):
    from tcblran_jax import control, systems
    from tcblran_jax.config import ConfigError
    from tcblran_jax.control import loop

    with pytest.raises(ConfigError, match="control.horizon=10000 exceeds the limit of 1000 steps"):
        control.MPC(horizon=10**4)
    system, basis = systems.make_system("pendulum"), np.eye(2)
    monkeypatch.setenv("TCBLRAN_MEMORY_BYTES", "1e8")
    monkeypatch.setattr(loop, "_run", _never("the closed loop"))
    x0, reference = np.tile([0.5, 0.0], (50, 1)), np.zeros((50, 21, 2))
    with pytest.raises(ConfigError, match=r"this closed loop needs at least .* \(TCBLRAN_MEMORY_BYTES=1e8\): 50 initial "
                                          r"states x 1 members of control.horizon=500 QPs") as err:
        control.closed_loop(control.MPC(horizon=500), control.oracle_predictor(system, basis, 0.1),
                            control.Plant(system, basis, 0.1), x0, reference)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("spec, arrays, needle", [
    ({"reencode_every": 0}, {}, "spec reencode_every=0 must be an int >= 1 or null"),
    ({"reencode_every": -3}, {}, "spec reencode_every=-3"),
    ({}, {"config": np.asarray(json.dumps({"model": {"reencode_every": -1}}))}, "config model.reencode_every=-1"),
    ({}, {"scaler_span": np.asarray(0.0)}, "scaler span: 1 value\\(s\\) <= 0"),
    ({}, {"scaler_span": np.asarray(-1.0)}, "scaler span: 1 value\\(s\\) <= 0"),
    ({}, {"scaler_low": np.asarray(np.nan)}, "scaler low: contains NaN or Inf"),
    ({}, {"scaler_low": np.asarray("low")}, "scaler low: expected numbers, got <U3"),
    ({}, {"diverged": np.asarray([0.5, 2.0])}, "diverged: expected 2 bools \\(one per seed\\), got float64"),
    ({"hidden": "16"}, {}, "its spec is invalid \\(hidden='16' must be an int >= 1\\)"),
    ({"dt": -0.1}, {}, "its spec is invalid \\(dt=-0.1 must be > 0\\)"),
])
def test_28_08_values_read_from_an_export_are_checked(reference_model, spec, arrays, needle, tmp_path):
    from tcblran_jax import export

    np.savez(tmp_path / "model.npz", **_export_arrays(reference_model, spec, **arrays))
    with pytest.raises(DataError, match=needle) as err:
        export.load_model(str(tmp_path / "model.npz"))
    assert "\n" not in str(err.value)


def test_28_08_a_non_finite_weight_in_an_export_is_refused(reference_model, tmp_path):
    from tcblran_jax import export

    kernel = np.array(export.npz_arrays(reference_model)["decoder/dense1/kernel"])
    kernel[1, 0, 0] = np.nan
    np.savez(tmp_path / "model.npz", **_export_arrays(reference_model, **{"decoder/dense1/kernel": kernel}))
    with pytest.raises(DataError, match="params decoder/dense1/kernel: 1 NaN or Inf weight"):
        export.load_model(str(tmp_path / "model.npz"))


def _scaler(key, value):
    return lambda results: results["data"]["scaler"].update({key: value})


@pytest.mark.parametrize("edit, needle", [
    (_scaler("span", 0), "scaler span: 1 value\\(s\\) <= 0"),
    (_scaler("span", -1), "scaler span: 1 value\\(s\\) <= 0"),
    (_scaler("span", None), "scaler span: expected numbers, got object"),
    (_scaler("low", "abc"), "scaler low: expected numbers, got <U3"),
    (_scaler("low", ["a", "b"]), "scaler low: expected numbers, got <U1"),
    (_scaler("low", [[1.0, 2.0], [3.0]]), "scaler low: not an array of numbers"),
    (_scaler("low", [[1.0, 2.0]]), "scaler low: shape \\(1, 2\\), expected \\(\\) or \\(64,\\)"),
    (lambda r: r["config"]["model"].update(reencode_every=0), "config model.reencode_every=0 must be an int >= 1"),
    (lambda r: r.update(diverged=[{"seed": 7, "epoch": 3}]), "does not name one of the seeds 0..1 once"),
    (lambda r: r.update(diverged=[{"seed": 1, "epoch": 3}, {"seed": 1, "epoch": 4}]), "seeds 0..1 once"),
    (lambda r: r.update(diverged=[{"seed": True, "epoch": 3}]), "does not name one of the seeds"),
    (lambda r: r["model"].update(obs_dim="64"), "obs_dim='64' must be an int >= 1"),
    (lambda r: r["model"].update(dt=0), "dt=0.0 must be > 0"),
    (lambda r: r["data"].update(obs_dim="64"), "data record's obs_dim='64' differs from its model record's 64"),
    (lambda r: r["model"]["lift"].update(_target_="builtins.print"), r"allow_target=\[builtins.print\]"),
])
def test_28_08_and_09_values_read_from_a_run_folder_are_checked_in_one_line(reference_run, edit, needle, tmp_path):
    from tcblran_jax import loading
    from tcblran_jax.cli import BAD_INPUT

    run = _copied_run(reference_run, tmp_path, edit)
    with pytest.raises(BAD_INPUT, match=needle) as err:  # what the predict command prints as `error: ...`, exit 2
        loading.load_run(str(run))
    assert "\n" not in str(err.value)


def test_28_08_predict_warns_of_non_finite_inputs_or_predictions_but_not_under_jit(reference_model):
    import warnings

    import jax

    y0, u = np.zeros((2, reference_model.obs_dim)), np.zeros((2, 5, 1))
    with pytest.warns(RuntimeWarning, match="NaN or Inf values: y0 has 128, the prediction has"):
        reference_model.predict(np.full_like(y0, np.nan), u, "median")
    with pytest.warns(RuntimeWarning, match="NaN or Inf values: the prediction has"):
        reference_model.predict(y0, np.full_like(u, 1e30))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        reference_model.predict(y0, u)
        jax.jit(reference_model.predict)(np.full_like(y0, np.nan), u)  # traced: pure, nothing is checked


@pytest.mark.parametrize("method, args, needle", [
    ("predict", ("abc", np.zeros((2, 5, 1))), "y0: dtype <U3, expected an array of numbers"),
    ("predict", (np.zeros((2, 64)), np.zeros((2, 5, 1), dtype=object)), "u: dtype object"),
    ("predict", ([[0.0] * 64, [0.0] * 3], np.zeros((2, 5, 1))), "y0: not an array of numbers"),
    ("encode", ([[1.0, 2.0], [3.0]],), "y: not an array of numbers"),
    ("decode", (np.full((2, 12), None),), "z: dtype object"),
    ("step_matrix", (["a"],), "u: dtype <U1"),
])
def test_28_09_bad_arrays_given_to_the_model_are_a_data_error_naming_the_argument(reference_model, method, args,
                                                                                  needle):
    with pytest.raises(DataError, match=needle) as err:
        getattr(reference_model, method)(*args)
    assert "\n" not in str(err.value)


def test_28_10_a_dangling_or_looping_link_in_a_data_folder_is_refused_by_name(tmp_path):
    from tcblran_jax import episodes, files

    np.savez(tmp_path / "a.npz", y=np.zeros((40, 2)), u=np.zeros((39, 1)), dt=0.1)
    (tmp_path / "b.npz").symlink_to(tmp_path / "gone.npz")
    for read in (episodes.load_episodes, files.file_digest):
        with pytest.raises(DataError, match="b.npz'.*symbolic link to nothing"):
            read(str(tmp_path))
    (tmp_path / "b.npz").unlink()
    (tmp_path / "c.npz").symlink_to(tmp_path / "d.npz")
    (tmp_path / "d.npz").symlink_to(tmp_path / "c.npz")
    with pytest.raises(DataError, match="c.npz'.*a loop"):
        files.npz_files(str(tmp_path))


def test_28_10_a_missing_logger_package_is_named(tmp_path, monkeypatch):
    import sys

    from tcblran_jax import loggers
    from tcblran_jax.choices import Logger
    from tcblran_jax.config import ConfigError

    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # import tensorboardX fails
    with pytest.raises(ConfigError) as err:
        loggers.open_writers([Logger.tensorboard], str(tmp_path), [])
    assert str(err.value) == ("run.loggers: tensorboard needs the package 'tensorboardX', which cannot be imported: "
                              "pip install 'tcblran-jax[tracking]'")

    class Unimportable:
        def __init__(self, *args, **kwargs):
            raise ImportError("a broken installation")  # an ImportError without a module name

    monkeypatch.setitem(loggers.WRITERS, "wandb", Unimportable)
    with pytest.raises(ConfigError, match="run.loggers: wandb needs the package 'wandb'"):
        loggers.open_writers([Logger.wandb], str(tmp_path), [])


def test_28_10_a_file_that_is_not_a_zip_archive_is_called_so(tmp_path):
    from tcblran_jax.files import read_npz

    (tmp_path / "text.npz").write_text("not an archive")
    np.save(tmp_path / "lone.npy", np.zeros(3))
    for name in ("text.npz", "lone.npy"):
        with pytest.raises(DataError) as err:
            read_npz(str(tmp_path / name), "data.path")
        assert "it is not an .npz (zip) archive" in str(err.value) and "pickle" not in str(err.value)


@pytest.mark.parametrize("name", ["horizon", "iterations", "qp_iterations"])
def test_28_10_mpc_refuses_a_bool_for_an_int(name):
    from tcblran_jax import control
    from tcblran_jax.config import ConfigError

    with pytest.raises(ConfigError, match=f"control.{name}=True must be an int >= 1"):
        control.MPC(**{name: True})
