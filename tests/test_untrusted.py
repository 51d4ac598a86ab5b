"""The fault suite: run folders are untrusted input, a run owns its folder, nothing wrong is silent.

One test per defect of the reliability audit (numbered as there), then property tests of the
config validator. Runs are tiny (pendulum, 2 seeds, 16 hidden units) and in process, except the
lock test, which needs a second process to hold the lock.
"""

import json
import os
import signal
import stat
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tcblran_jax import checkpoint as ckpt_lib
from tcblran_jax import atomic
from tcblran_jax import claim as claim_lib
from tcblran_jax import config as config_lib
from tcblran_jax import evaluate as eval_lib
from tcblran_jax import folder as folder_lib
from tcblran_jax import identity as identity_lib
from tcblran_jax import inference
from tcblran_jax import loading as loading_lib
from tcblran_jax import run as run_lib
from tcblran_jax import trainer as trainer_lib
from tcblran_jax.cli import refuse_bad_input
from tcblran_jax.config import ConfigError
from tcblran_jax.data import DataError, noise_variance

TINY = {"train": {"seeds": 2, "epochs": 10}, "model": {"hidden": 16}, "peers": ["dmdc"],
        "run": {"log_every": 5, "checkpoint_every": 5, "checkpoint_min_s": 0}}


def tiny(**sections) -> config_lib.Config:
    merged = {k: dict(v) for k, v in TINY.items() if isinstance(v, dict)} | {"peers": TINY["peers"]}
    for section, values in sections.items():
        merged[section] = merged.get(section, {}) | values
    return config_lib.to_config(merged)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("finished")
    results = run_lib.train_and_evaluate(tiny(), str(out))
    return out, results


def _copy_run(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


# 1. a results file never makes a reader import or call what it names
def test_01_a_recorded_target_is_refused_without_importing_it(finished, tmp_path):
    marker = tmp_path / "imported"
    (tmp_path / "evil_mod.py").write_text(f"open({str(marker)!r}, 'w').close()\nmake = print\n")
    sys.path.insert(0, str(tmp_path))
    try:
        _, results = finished
        doctored = json.loads(json.dumps(results))
        doctored["config"]["system"]["_target_"] = "evil_mod.make"
        with pytest.raises(ConfigError, match="will not import"):
            run_lib.rebuild_dataset(doctored, "validation")
        assert not marker.exists()
    finally:
        sys.path.remove(str(tmp_path))


def test_01_the_studies_refuse_a_recorded_target(finished, tmp_path):
    from tcblran_studies import ablation, data_seeds

    marker = tmp_path / "imported"
    (tmp_path / "evil_mod2.py").write_text(f"open({str(marker)!r}, 'w').close()\nmake = print\n")
    sys.path.insert(0, str(tmp_path))
    try:
        run = _copy_run(finished[0], tmp_path / "run")
        results = json.loads((run / "results.json").read_text())
        results["config"]["system"]["_target_"] = "evil_mod2.make"
        (run / "results.json").write_text(json.dumps(results))
        for study in (ablation.ablate_run, data_seeds.validation_scores):
            with pytest.raises(ConfigError, match=r"allow_target=\[evil_mod2.make\]"):
                study(str(run))
        assert not marker.exists()
    finally:
        sys.path.remove(str(tmp_path))


def test_01_an_allowed_target_is_used(finished):
    _, results = finished
    doctored = json.loads(json.dumps(results))
    doctored["config"]["system"]["_target_"] = "tcblran_jax.systems.pendulum"
    dataset = run_lib.rebuild_dataset(doctored, "test", allowed_targets=("tcblran_jax.systems.pendulum",))
    np.testing.assert_array_equal(dataset.y_train, run_lib.build_dataset(tiny()).y_train)


# issue 28, class 1: recorded parameters are data; nothing nested in them is built, nothing resolved
def test_28_01_nested_targets_in_recorded_parameters_are_never_built(finished, tmp_path):
    from tcblran_jax.control import MPC, Task
    from tcblran_studies import ablation
    from tcblran_studies import control as control_study

    victim, marker = tmp_path / "victim.txt", tmp_path / "imported"
    victim.write_text("keep me")
    (tmp_path / "evil_nested.py").write_text(f"open({str(marker)!r}, 'w').close()\ndef make(**kw):\n    return 1.0\n")
    sys.path.insert(0, str(tmp_path))
    try:
        run = _copy_run(finished[0], tmp_path / "run")
        results = json.loads((run / "results.json").read_text())
        results["config"]["system"]["_target_"] = "tcblran_jax.systems.pendulum"
        allowed = ("tcblran_jax.systems.pendulum",)
        for nested in ({"_target_": "builtins.open", "_args_": [str(victim), "w"]}, {"_target_": "evil_nested.make"}):
            results["config"]["system"]["params"] = {"l": nested}
            (run / "results.json").write_text(json.dumps(results))
            with pytest.raises(ConfigError, match=r"system\.params\.l\._target_: parameters are plain values"):
                control_study.problem(str(run), control_study.Setting(Task.track, MPC()), allowed)
            with pytest.raises(ConfigError, match=r"system\.params\.l\._target_"):
                ablation.ablate_run(str(run), allowed_targets=allowed)
        fresh = tiny(system={"_target_": "tcblran_jax.systems.pendulum", "params": {"l": {"_target_": "evil_nested.make"}}})
        with pytest.raises(ConfigError, match=r"system\.params\.l\._target_"):
            run_lib.build_dataset(fresh)  # a user's own config: plain values too
        assert victim.read_text() == "keep me" and not marker.exists()
    finally:
        sys.path.remove(str(tmp_path))


def test_28_01_a_recorded_config_is_read_without_resolving_interpolations(finished, tmp_path, monkeypatch):
    from omegaconf import OmegaConf

    marker = tmp_path / "resolved"
    OmegaConf.register_new_resolver("tcblran_test_marker", lambda: marker.write_text("x") and "tcblran", replace=True)
    monkeypatch.setenv("TCBLRAN_TEST_SECRET", "secret")
    run = _copy_run(finished[0], tmp_path / "run")
    results = json.loads((run / "results.json").read_text())
    for value in ("${tcblran_test_marker:}", "${oc.env:TCBLRAN_TEST_SECRET}"):
        results["config"]["model"]["name"] = value
        (run / "results.json").write_text(json.dumps(results))
        for read in (lambda: loading_lib.load_run(str(run)), lambda: run_lib.recorded_config(results)):
            with pytest.raises(ConfigError, match=r"interpolation at model\.name"):
                read()
    assert not marker.exists()
    with pytest.raises(ConfigError, match="invalid configuration: .*no_such_key"):  # the API: one line, not OmegaConf's
        config_lib.to_config({"train": {"lr": "${no_such_key}"}})


# issue 28, class 7: the learned controllers leave out the seeds that diverged in training, and say so
def test_28_07_control_leaves_out_diverged_seeds_and_says_which(finished, tmp_path):
    from tcblran_jax.control import MPC, Task
    from tcblran_studies import control as control_study

    run = _copy_run(finished[0], tmp_path / "run")
    results = json.loads((run / "results.json").read_text())
    results["diverged"] = [{"seed": 1, "epoch": 3}]
    (run / "results.json").write_text(json.dumps(results))
    prob = control_study.problem(str(run), control_study.Setting(Task.track, MPC(), anchors=False))
    assert prob.controllers["tcblran"].members == 1
    np.testing.assert_array_equal(prob.controllers["tcblran"].params["net"]["A"], prob.model.params["A"][:1])
    assert control_study.divergence_note(prob.model) == "seeds [1] diverged in training and are left out of the learned controllers"


# 2. a run owns its folder while it runs; the lock dies with its process
def test_02_a_folder_in_use_is_refused_and_a_killed_holder_leaves_no_stale_lock(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import time
        from tcblran_jax import folder
        with folder.owned({str(tmp_path)!r}):
            print("held", flush=True)
            time.sleep(120)
        """)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(ConfigError, match=f"in use by another run \\(host .*, pid {holder.pid}\\)"):
            run_lib.train_and_evaluate(tiny(), str(tmp_path))
        assert folder_lib.in_use(str(tmp_path))
        assert not (tmp_path / "results.json").exists() and not (tmp_path / "config.yaml").exists()
        with pytest.raises(ConfigError, match="lies in a run folder that a run is using"):
            folder_lib.check_output(str(tmp_path / "predictions.npz"), ())
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
        holder.stdout.close()
    assert not folder_lib.in_use(str(tmp_path))
    with folder_lib.owned(str(tmp_path)):
        pass


# 3. deleting checkpoints does not let another config replace a finished run
def test_03_a_finished_run_is_replaced_only_with_overwrite(finished, tmp_path):
    out = _copy_run(finished[0], tmp_path / "run")
    (out / "checkpoints").rename(tmp_path / "elsewhere")
    before = {n: (out / n).read_bytes() for n in ("results.json", "metrics.jsonl", "config.yaml")}
    with pytest.raises(ConfigError, match="run.overwrite=true"):
        run_lib.train_and_evaluate(tiny(model={"gamma_tc": 0.0}), str(out))
    assert {n: (out / n).read_bytes() for n in before} == before
    results = run_lib.train_and_evaluate(tiny(model={"gamma_tc": 0.0}, run={"overwrite": True}), str(out))
    assert results["config"]["model"]["gamma_tc"] == 0.0
    assert json.loads((out / "results.json").read_text())["fingerprint"] == results["fingerprint"]


# 4. a from_file run is fingerprinted by the data, not the path
def test_04_a_changed_data_file_is_refused_on_rerun_and_rebuild(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "traj.npz"
    y = np.cumsum(rng.normal(size=(40, 3)), axis=0)
    np.savez(path, y=y, u=rng.uniform(-1, 1, (39, 1)), dt=0.1)
    cfg = tiny(system={"name": "from_file", "n_train": None}, data={"path": str(path)}, train={"batch_size": 8})
    results = run_lib.train_and_evaluate(cfg, str(tmp_path / "run"))
    assert results["data"]["sha256"] == identity_lib.data_digest(cfg)
    np.savez(path, y=y + 1e-3, u=rng.uniform(-1, 1, (39, 1)), dt=0.1)
    with pytest.raises(ConfigError, match="another config"):
        run_lib.train_and_evaluate(config_lib.to_config(config_lib.recorded(cfg) | {"run": {"resume": True}}),
                                   str(tmp_path / "run"))
    with pytest.raises(ConfigError, match="has changed since the run read it"):
        run_lib.rebuild_dataset(results)


# 5. Hydra's append form for a key the schema lacks is refused
def test_05_an_appended_unknown_key_is_refused(compose_raw):
    with pytest.raises(ConfigError, match=r"train\.epoch\b"):
        config_lib.to_config(compose_raw(["+train.epoch=20"]))


# 6. non-finite config values are refused before compute
@pytest.mark.parametrize("override, name", [({"train": {"lr": float("inf")}}, "train.lr"),
                                            ({"noise": {"snr_db": float("inf")}}, "noise.snr_db"),
                                            ({"system": {"x0": [0.8, float("nan")]}}, "system.x0.1")])
def test_06_non_finite_values_are_refused(override, name):
    with pytest.raises(ConfigError, match=f"{name}.* must be finite"):
        config_lib.validate(config_lib.to_config(override))


# 7. a flipped bit in a checkpoint is detected and the checkpoint set aside
def test_07_a_corrupted_checkpoint_is_set_aside(finished, tmp_path):
    out = _copy_run(finished[0], tmp_path / "run")
    ckpts = ckpt_lib.Checkpoints(str(out / "checkpoints"))
    latest = ckpts.latest_epoch()
    files = sorted(p for p in (out / "checkpoints" / str(latest)).rglob("*")
                   if p.is_file() and p.name != ckpt_lib.DIGEST and p.stat().st_size > 64)
    data = bytearray(files[0].read_bytes())
    data[len(data) // 2] ^= 0x01
    files[0].write_bytes(bytes(data))
    with pytest.raises(ValueError, match="corrupted"):
        ckpts.verify(latest)
    like = trainer_lib.fresh_state(tiny(), run_lib.step_config(tiny(), run_lib.build_dataset(tiny())))
    _, meta = trainer_lib.restore_latest_readable(ckpts, like, str(out))
    assert meta["epoch"] < latest and (out / ckpt_lib.UNREADABLE / str(latest)).is_dir()
    ckpts.close()


def test_07_a_checkpoint_killed_before_its_digest_is_used(finished, tmp_path, caplog):
    out = _copy_run(finished[0], tmp_path / "run")
    ckpts = ckpt_lib.Checkpoints(str(out / "checkpoints"))
    latest = ckpts.latest_epoch()
    (out / "checkpoints" / str(latest) / ckpt_lib.DIGEST).unlink()  # killed between orbax's rename and the digest
    like = trainer_lib.fresh_state(tiny(), run_lib.step_config(tiny(), run_lib.build_dataset(tiny())))
    _, meta = trainer_lib.restore_latest_readable(ckpts, like, str(out))
    ckpts.close()
    assert meta["epoch"] == latest and "restoring it unverified" in caplog.text


# 8. a refused resume leaves the folder's config.yaml alone
def test_08_a_refused_resume_does_not_rewrite_config_yaml(finished, tmp_path):
    out = _copy_run(finished[0], tmp_path / "run")
    (out / "results.json").unlink()
    before = (out / "config.yaml").read_bytes()
    with pytest.raises(ConfigError, match="different config"):
        run_lib.train_and_evaluate(tiny(model={"gamma_tc": 0.5}, run={"resume": True}), str(out))
    assert (out / "config.yaml").read_bytes() == before


# 9. noise that makes the data non-finite is refused, however extreme the level
def test_09_extreme_noise_levels_are_refused(tmp_path):
    for snr in (-4000.0, 4000.0):
        with pytest.raises(ConfigError, match="noise.snr_db"):
            config_lib.validate(tiny(noise={"snr_db": snr}))
    with pytest.raises(DataError, match="noise.snr_db"):
        noise_variance(np.full((4, 2), 1e300), -10.0)
    rng = np.random.default_rng(1)
    np.savez(tmp_path / "huge.npz", y=1e307 * rng.normal(size=(40, 2)), u=rng.normal(size=(39, 1)), dt=0.1)
    cfg = tiny(system={"name": "from_file", "n_train": None}, data={"path": str(tmp_path / "huge.npz")},
               train={"batch_size": 8}, noise={"snr_db": 20.0})
    with pytest.raises(DataError):
        run_lib.build_dataset(cfg)


# 10. the chunk length is validated
@pytest.mark.parametrize("value", [0, -5])
def test_10_log_every_must_be_positive(value):
    with pytest.raises(ConfigError, match="run.log_every"):
        config_lib.validate(tiny(run={"log_every": value}))


# 11. metrics that cannot be computed are an error, never a silent null
@pytest.mark.parametrize("y, what", [(np.zeros((0, 5, 2)), "empty"), (np.ones((3, 5, 2)) * [[[1.0]], [[0.0]], [[1.0]]], "is zero"),
                                     (np.full((2, 5, 2), 1e300), "overflows")])
def test_11_undefined_relative_errors_are_refused(y, what):
    with pytest.raises(DataError, match=what):
        eval_lib.check_targets(y, np.eye(2))


def test_11_a_test_set_with_a_zero_state_fails_the_run(tmp_path):
    rng = np.random.default_rng(2)
    y = np.cumsum(rng.normal(size=(40, 2)), axis=0)
    test_y = rng.normal(size=(3, 6, 2))
    test_y[1, 3] = 0.0
    np.savez(tmp_path / "t.npz", y=y, u=rng.normal(size=(39, 1)), dt=0.1, test_y0=test_y[:, 0],
             test_u=rng.normal(size=(3, 5, 1)), test_y=test_y)
    cfg = tiny(system={"name": "from_file", "n_train": None}, data={"path": str(tmp_path / "t.npz")},
               train={"batch_size": 8})
    with pytest.raises(DataError, match="trajectory 1 at step 3 is zero"):
        run_lib.train_and_evaluate(cfg, str(tmp_path / "run"))
    assert not (tmp_path / "run" / "results.json").exists() and not (tmp_path / "run" / "checkpoints").exists()


# 12. predict says when seeds diverged or outputs are not finite, and never overwrites its input
def test_12_predict_warns_and_refuses_to_overwrite_its_input(finished, tmp_path):
    y = np.ones((3, 2, 4, 1))
    assert inference.ensemble_members(y, set()) == ([0, 1, 2], [])
    kept, warnings = inference.ensemble_members(y, {0, 1, 2})
    assert kept == [0, 1, 2] and "every seed diverged" in warnings[0]
    y[1, 0, 0, 0] = np.nan
    kept, warnings = inference.ensemble_members(y, {1})
    assert kept == [0, 2] and "seeds [1] diverged" in warnings[0] and "1 predicted values are not finite" in warnings[1]
    run_dir, _ = finished
    inputs = tmp_path / "in.npz"
    np.savez(inputs, y0=np.zeros((1, 64)), u=np.zeros((1, 3, 1)))
    for output, needle in ((inputs, "also an input"), (tmp_path, "is a folder")):
        with pytest.raises(ConfigError, match=needle):
            inference.run({"run_dir": str(run_dir), "input": str(inputs), "output": str(output)})
    out = inference.run({"run_dir": str(run_dir), "input": str(inputs), "output": str(tmp_path / "out.npz")})
    assert list(out["warnings"]) == [] and np.load(tmp_path / "out.npz")["warnings"].size == 0


# 13. one-line errors where tracebacks were
def test_13_bad_targets_params_folders_and_results_are_config_errors(tmp_path, finished):
    with pytest.raises(ConfigError, match="cannot be imported"):
        run_lib.build_dataset(tiny(system={"_target_": "no_such_module.make"}))
    with pytest.raises(ConfigError, match="failed with system.params"):
        run_lib.build_dataset(tiny(system={"_target_": "tcblran_jax.systems.pendulum", "params": {"mass": 1.0}}))
    with pytest.raises(ConfigError, match="bad parameters for system 'pendulum'"):
        run_lib.build_dataset(tiny(system={"params": {"mass": 1.0}}))
    (tmp_path / "a_file").write_text("")
    with pytest.raises(ConfigError, match="is a file, not a folder"):
        run_lib.train_and_evaluate(tiny(), str(tmp_path / "a_file"))
    torn = _copy_run(finished[0], tmp_path / "torn")
    (torn / "results.json").write_text('{"config": {')
    with pytest.raises(ConfigError, match="not a readable results file"):
        loading_lib.read_results(str(torn))
    with pytest.raises(ConfigError, match="unreadable; pass run.overwrite=true"):
        run_lib.train_and_evaluate(tiny(), str(torn))


def test_13_file_system_refusals_are_one_line_exit_2(capsys):
    @refuse_bad_input
    def read_only():
        raise PermissionError(13, "Permission denied", "/runs/a/results.json")

    with pytest.raises(SystemExit) as exit_info:
        read_only()
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "Permission denied" in err and len(err.strip().splitlines()) == 1


# 14. result files get the umask's permissions
def test_14_result_files_follow_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        atomic.write_json_atomic(str(tmp_path / "r.json"), {"a": 1})
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "r.json").stat().st_mode) == 0o640


# 15. k_tm against the batch, for file data too
def test_15_k_tm_larger_than_the_batch_is_refused_for_file_data(tmp_path):
    rng = np.random.default_rng(3)
    np.savez(tmp_path / "t.npz", y=np.cumsum(rng.normal(size=(40, 2)), axis=0), u=rng.normal(size=(39, 1)), dt=0.1)
    cfg = config_lib.validate(tiny(system={"name": "from_file", "n_train": None}, data={"path": str(tmp_path / "t.npz")},
                                   train={"batch_size": 4}, model={"k_m": 6, "k_tm": 6}))
    with pytest.raises(ConfigError, match="model.k_tm=6 must be <= train.batch_size=4"):
        run_lib.step_config(cfg, run_lib.build_dataset(cfg))


# 16. a seed's numbers and the seed count: bit-identical with `map`, to a pinned tolerance with `vmap`
def _seed0_error(tmp_path, seeds: int, batching: str) -> float:
    cfg = tiny(train={"seeds": seeds, "epochs": 60}, run={"devices": 1, "batching": batching, "log_every": 60})
    out = tmp_path / f"{seeds}_{batching}"
    return run_lib.train_and_evaluate(cfg, str(out))["evaluation"]["per_seed"][0]["mean"]


@pytest.mark.slow  # four runs: ~25 s
def test_16_a_seeds_result_and_the_seed_count(tmp_path):
    mapped = [_seed0_error(tmp_path, s, "map") for s in (2, 4)]
    assert mapped[0] == mapped[1]
    batched = [_seed0_error(tmp_path, s, "vmap") for s in (1, 4)]
    assert batched[0] != batched[1]  # batched kernels round differently (docs/method.md §13)
    assert abs(batched[1] - batched[0]) / batched[0] < 0.02


# property tests of the config validator: any value is accepted or refused by name, never a crash
_NUMBERS = st.one_of(st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True), st.none())
_FIELDS = ["train.lr", "train.epochs", "train.batch_size", "train.seeds", "train.grad_clip", "model.k_m", "model.k_tm",
           "model.gamma_tc", "model.reencode_every", "system.dt", "system.n_train", "noise.snr_db", "run.log_every",
           "run.checkpoint_every", "data.num_eval", "data.eval_steps"]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(field=st.sampled_from(_FIELDS), value=_NUMBERS)
def test_config_values_are_accepted_or_refused_by_name(field, value):
    section, key = field.split(".")
    try:
        cfg = config_lib.validate(config_lib.to_config({section: {key: value}}))
    except ConfigError as err:
        assert field in str(err) or "horizon" in str(err) or "training window" in str(err), str(err)
        return
    assert getattr(getattr(cfg, section), key) == value


# a config field added since a run was made does not orphan the run
def _legacy(record: dict, drop=("train", "ema_decay"), **changes) -> dict:
    """`record` as a version before the field `drop` existed wrote it (config and fingerprint)."""
    config = json.loads(json.dumps(record["config"]))
    del config[drop[0]][drop[1]]
    for dotted, value in changes.items():
        section, key = dotted.split("__")
        config[section][key] = value
    return record | {"config": config, "fingerprint": identity_lib.record_hash(config, None)}


def test_a_run_made_before_a_config_field_existed_is_the_same_run(finished, tmp_path):
    cfg, record = tiny(), finished[1]
    assert identity_lib.same_run(cfg, None, record)
    assert identity_lib.same_run(cfg, None, _legacy(record))  # completed with today's default: ema_decay 0
    assert not identity_lib.same_run(cfg, None, _legacy(record, train__lr=0.5))  # another config
    assert not identity_lib.same_run(tiny(train={"ema_decay": 0.9}), None, _legacy(record))
    forged = _legacy(record) | {"fingerprint": record["fingerprint"][::-1]}
    assert not identity_lib.same_run(cfg, None, forged)  # its config does not hash to its fingerprint
    assert not identity_lib.same_run(cfg, "0" * 64, _legacy(record))  # another data file
    # end to end: the finished run in the old format is re-evaluated, not refused
    out = _copy_run(finished[0], tmp_path / "run")
    (out / "results.json").write_text(json.dumps(_legacy(record)))
    resumed = run_lib.train_and_evaluate(tiny(run={"resume": True}), str(out))
    assert resumed["evaluation"]["summary"] == record["evaluation"]["summary"]
    assert json.loads((out / "results.json").read_text())["fingerprint"] == record["fingerprint"]


# issue 28: a run folder is owned
def _snapshot(folder) -> dict:
    """Every entry under `folder`: a file's bytes, a link's target, a folder's mark."""
    entries = {}
    for root, dirs, files in os.walk(folder):
        for name in dirs + files:
            path = os.path.join(root, name)
            if os.path.islink(path):
                entries[os.path.relpath(path, folder)] = ("link", os.readlink(path))
            elif os.path.isdir(path):
                entries[os.path.relpath(path, folder)] = ("folder",)
            else:
                with open(path, "rb") as f:
                    entries[os.path.relpath(path, folder)] = f.read()
    return entries


def _predict(run_dir, inputs, output, **options) -> dict:
    return inference.run({"run_dir": str(run_dir), "input": str(inputs), "output": str(output)} | options)


def test_28_2_predict_and_export_write_nothing_into_a_run_folder(finished, tmp_path):
    from omegaconf import OmegaConf

    from experiments import export as export_command

    run, other = _copy_run(finished[0], tmp_path / "run"), _copy_run(finished[0], tmp_path / "other")
    inputs = tmp_path / "in.npz"
    np.savez(inputs, y0=np.zeros((1, 64)), u=np.zeros((1, 3, 1)))
    digest = sorted((run / "checkpoints").glob(f"*/{ckpt_lib.DIGEST}"))[0]
    before = _snapshot(tmp_path)
    for output in (run / "metrics.jsonl", other / "results.json", digest, run / "new" / "deep" / "out.npz"):
        with pytest.raises(ConfigError, match="lies in the run folder .* name a file outside it"):
            _predict(run, inputs, output, overwrite=True)
    export = lambda **options: export_command.write(OmegaConf.merge(  # noqa: E731
        OmegaConf.structured(export_command.ExportConfig), {"run_dir": str(run)}, options))
    for output in (run / "config.yaml", other / "model.npz", run / "checkpoints" / "model.npz"):
        with pytest.raises(ConfigError, match="lies in the run folder"):
            export(output=str(output), overwrite=True)
    assert _snapshot(tmp_path) == before
    assert export() == str(run / "model.npz")  # the exporter's documented default
    with pytest.raises(ConfigError, match=r"model.npz' exists; pass overwrite=true to replace it"):
        export(output=str(run / "model.npz"))
    export(overwrite=True)
    study = run / "control_track" / "control.json"  # experiments.control's documented default
    folder_lib.check_output(str(study), (), default=str(study))
    with pytest.raises(ConfigError, match="lies in the run folder"):
        folder_lib.check_output(str(other / "control_track" / "control.json"), (), default=str(study))
    mine = tmp_path / "mine.npz"
    mine.write_bytes(b"the user's")
    with pytest.raises(ConfigError, match="exists; pass overwrite=true"):
        _predict(run, inputs, mine)
    assert mine.read_bytes() == b"the user's"
    assert _predict(run, inputs, mine, overwrite=True)["y"].shape == (2, 1, 4, 64)


def test_28_3_overwrite_and_a_fresh_run_touch_nothing_a_run_did_not_write(tmp_path):
    mine = tmp_path / "mine"
    for name in ("wandb", "checkpoints", "tensorboard"):
        (mine / name).mkdir(parents=True)
        (mine / name / "notes.txt").write_text(name)
    (mine / "metrics.csv").write_text("epoch,loss\n")
    before = _snapshot(mine)
    with pytest.raises(ConfigError, match=r"holds checkpoints/, metrics.csv, tensorboard/ and wandb/, which no run of "
                                          "this project wrote"):
        run_lib.train_and_evaluate(tiny(run={"overwrite": True}), str(mine))
    assert _snapshot(mine) == before
    user = tmp_path / "user"
    user.mkdir()
    (user / "config.yaml").write_text("mine: true\n")
    with pytest.raises(ConfigError, match="holds config.yaml, which no run of this project wrote"):
        run_lib.train_and_evaluate(tiny(), str(user))
    assert _snapshot(user) == {"config.yaml": b"mine: true\n"}


def test_28_3_a_folder_is_the_projects_by_its_manifest_or_its_digests(finished, tmp_path):
    out = _copy_run(finished[0], tmp_path / "run")
    overwrite = lambda: run_lib.folder_claim(tiny(run={"overwrite": True}), str(out), None).check()  # noqa: E731
    runs_own = {"results.json", "timing.json", "config.yaml", "metrics.jsonl", "checkpoints"}
    assert set(overwrite().remove) == runs_own
    (out / "notes.txt").write_text("the user's")
    with pytest.raises(ConfigError, match=r"run.overwrite=true: .* holds notes.txt, which no run of this project wrote"):
        overwrite()
    (out / "notes.txt").unlink()
    (out / folder_lib.MANIFEST).unlink()  # a folder from before the manifest: its results verify
    assert set(overwrite().remove) == runs_own
    claimed = []  # what the manifest lists when the caller may write its own entries (Hydra's record)
    resumed = run_lib.train_and_evaluate(tiny(run={"resume": True}), str(out), own=(".hydra",),
                                         on_claim=lambda folder: claimed.append(claim_lib.read_manifest(folder)))
    assert resumed["evaluation"]["summary"] == finished[1]["evaluation"]["summary"]  # re-evaluated
    assert len(claimed) == 1 and runs_own | {".hydra"} <= set(claimed[0])
    (out / folder_lib.MANIFEST).unlink()
    (out / "results.json").unlink()  # ... or its checkpoints do, by their digests
    assert set(overwrite().remove) == runs_own - {"results.json"}
    for digest in (out / "checkpoints").glob(f"*/{ckpt_lib.DIGEST}"):
        digest.unlink()
    with pytest.raises(ConfigError, match="which no run of this project wrote"):
        overwrite()


def test_28_4_overwrite_refuses_a_symlink_before_removing_anything(finished, tmp_path):
    out = _copy_run(finished[0], tmp_path / "run")
    (out / "checkpoints").rename(tmp_path / "elsewhere")
    (out / "checkpoints").symlink_to(tmp_path / "elsewhere", target_is_directory=True)
    before = _snapshot(tmp_path)
    with pytest.raises(ConfigError, match="holds checkpoints \\(a symbolic link\\)"):
        run_lib.train_and_evaluate(tiny(run={"overwrite": True}), str(out))
    assert _snapshot(tmp_path) == before


_REFUSED = textwrap.dedent("""
    import hashlib, json, os, sys
    import hydra
    from experiments import CONF_DIR, run as command
    from tcblran_jax import folder

    def files(root):
        return {os.path.relpath(os.path.join(d, n), root): hashlib.sha256(open(os.path.join(d, n), "rb").read()).hexdigest()
                for d, _, names in os.walk(root) for n in names}

    def changes(before, root):
        after = files(root)
        return sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))

    def run(main, *overrides):
        sys.argv = ["experiments.run", *overrides]
        try:
            main()
        except SystemExit as err:
            return err.code
        return 0

    out, mirror, small = sys.argv[1], sys.argv[2], sys.argv[3:]
    report, before = {"codes": [], "changed": []}, files(out)
    report["codes"].append(run(command.main, *small, f"hydra.run.dir={out}"))  # another config than the run there
    report["changed"].append(changes(before, out))
    with folder.owned(out):  # a holder: the next process, an overwrite, loses the lock
        before = files(out)
        report["codes"].append(run(command.main, *small, "run.overwrite=true", f"hydra.run.dir={out}"))
        report["changed"].append(changes(before, out))
    record = lambda cfg: report.update(record=command.hydra_record(cfg))
    run(hydra.main(config_path=CONF_DIR, config_name="config", version_base="1.3")(record),
        *small, f"hydra.run.dir={mirror}", "hydra.output_subdir=.hydra")  # Hydra writes its own record there
    print(json.dumps(report))
""")


def test_28_5_a_refused_process_leaves_the_folder_and_its_hydra_record_as_they_were(finished, tmp_path):
    from tests.helpers import REPO, SMALL

    out = _copy_run(finished[0], tmp_path / "run")  # as experiments.run leaves a folder: Hydra's record, a job log
    (out / ".hydra").mkdir()
    for name in ("config.yaml", "hydra.yaml", "overrides.yaml"):
        (out / ".hydra" / name).write_text(f"{name} of the run that made the folder\n")
    (out / "run.log").write_text("the run's log\n")
    claim_lib.Takeover(str(out), (), claim_lib.read_manifest(str(out)) + (".hydra", "run.log")).apply()
    proc = subprocess.run([sys.executable, "-c", _REFUSED, str(out), str(tmp_path / "mirror"), *SMALL], cwd=REPO,
                          capture_output=True, text=True, timeout=300, env=dict(os.environ, PYTHONPATH=REPO))
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert (report["codes"], report["changed"]) == ([2, 2], [[], []]), report
    assert "holds a finished run of another config" in proc.stderr and "in use by another run" in proc.stderr
    for name, text in report["record"].items():  # what the run writes into .hydra/ once it owns the folder
        assert (tmp_path / "mirror" / ".hydra" / name).read_text() == text, name
    assert sorted(report["record"]) == ["config.yaml", "hydra.yaml", "overrides.yaml"]


# issue 30, item 7: a finished run is trained longer with run.extend=true, as if trained that long at once
def test_a_finished_run_is_extended_to_more_epochs_as_a_run_trained_that_long(finished, tmp_path):
    out = _copy_run(finished[0], tmp_path / "run")
    longer = tiny(train={"epochs": 20})
    with pytest.raises(ConfigError, match="run.extend=true continues a shorter one|another config"):
        run_lib.train_and_evaluate(tiny(train={"epochs": 20}, run={"resume": True}), str(out))
    extended = run_lib.train_and_evaluate(tiny(train={"epochs": 20}, run={"extend": True}), str(out))
    whole = run_lib.train_and_evaluate(longer, str(tmp_path / "whole"))
    assert extended["fingerprint"] == whole["fingerprint"] == identity_lib.fingerprint(longer)
    assert extended["evaluation"]["summary"] == whole["evaluation"]["summary"]
    assert (out / "metrics.jsonl").read_text() == (tmp_path / "whole" / "metrics.jsonl").read_text()
    with pytest.raises(ConfigError, match="another config"):  # shorter, or another setting: not an extension
        run_lib.train_and_evaluate(tiny(train={"epochs": 20, "lr": 0.02}, run={"extend": True}), str(out))


def test_a_refused_run_removes_the_folder_hydra_made_for_it_and_nothing_of_the_users(tmp_path):
    import time

    from tests.helpers import SMALL, cli

    users = tmp_path / "users_empty_folder"
    users.mkdir()
    time.sleep(0.05)
    since = time.time()
    assert not folder_lib.is_new_and_empty(str(users), since)  # made before the process: the user's
    time.sleep(0.05)  # beyond the file system's clock granularity
    made = tmp_path / "made"
    made.mkdir()
    assert folder_lib.is_new_and_empty(str(made), since)
    (made / folder_lib.LOCK).write_text("")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / folder_lib.LOCK).write_text("")
    (tmp_path / "other" / "notes.txt").write_text("mine")
    folder_lib.remove_left_behind(str(made))
    folder_lib.remove_left_behind(str(tmp_path / "other"))  # something else in it: left as it is
    assert not made.exists() and (tmp_path / "other" / "notes.txt").read_text() == "mine"
    assert (tmp_path / "other" / folder_lib.LOCK).exists()
    fresh = tmp_path / "outputs" / "run"  # through the command: a refusal after the lock is taken
    proc = cli("experiments.run", "system._target_=nosuchmod.make_system", f"hydra.run.dir={fresh}", *SMALL)
    assert proc.returncode == 2 and "nosuchmod" in proc.stderr
    assert not fresh.exists() and users.is_dir()
