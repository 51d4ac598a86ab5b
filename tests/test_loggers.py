"""Experiment tracking: CSV, TensorBoard and W&B writers carry exactly the rows of metrics.jsonl."""

import csv
import json
import math
import struct

import pytest

from tcblran_jax import config as config_lib
from tcblran_jax import run as run_lib


@pytest.fixture(scope="module")
def logged_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("logged")
    cfg = config_lib.to_config({"train": {"seeds": 2, "epochs": 10}, "model": {"hidden": 16}, "peers": ["dmdc"],
                                "run": {"log_every": 5, "loggers": ["jsonl", "csv", "tensorboard", "wandb"]}})
    run_lib.train_and_evaluate(cfg, str(out))
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    return out, rows


def test_csv_holds_every_epoch_and_seed_of_the_jsonl(logged_run):
    out, rows = logged_run
    with open(out / "metrics.csv") as f:
        table = list(csv.DictReader(f))
    assert [int(r["epoch"]) for r in table] == [r["epoch"] for r in rows] == list(range(10))
    for line, row in zip(table, rows):
        for seed in (0, 1):
            assert float(line[f"loss/seed{seed}"]) == pytest.approx(row["loss"][seed], rel=1e-12)
        assert float(line["loss/median"]) == pytest.approx(sum(row["loss"]) / 2, rel=1e-12)
        assert float(line["lr"]) == row["lr"]


def _tfrecords(path):
    """The records of a TFRecord file: uint64 length, its crc, the bytes, their crc."""
    data = path.read_bytes()
    at = 0
    while at < len(data):
        (length,) = struct.unpack("<Q", data[at:at + 8])
        yield data[at + 12:at + 12 + length]
        at += 12 + length + 4


def test_tensorboard_events_hold_the_scalars(logged_run):
    from tensorboardX.proto import event_pb2

    out, rows = logged_run
    (events,) = (out / "tensorboard").glob("events.out.tfevents.*")
    scalars = {}
    for record in _tfrecords(events):
        event = event_pb2.Event.FromString(record)
        for value in event.summary.value:
            scalars[(value.tag, event.step)] = value.simple_value
    for row in rows:
        assert scalars[("loss/seed1", row["epoch"])] == pytest.approx(row["loss"][1], rel=1e-6)
        assert math.isclose(scalars[("lr", row["epoch"])], row["lr"], rel_tol=1e-6)


def _wandb_records(path):
    """The records of a W&B `.wandb` file: LevelDB's log format (a 7-byte file header, 32 KiB blocks,
    each record a crc32, a uint16 length and a type: 1 whole, 2 first, 3 middle, 4 last)."""
    data, at, pending = path.read_bytes(), 7, b""
    while at + 7 <= len(data):
        room = 32768 - at % 32768
        if room < 7:  # a block's tail too short for a header is padding
            at += room
            continue
        _, length, kind = struct.unpack("<IHB", data[at:at + 7])
        pending += data[at + 7:at + 7 + length]
        at += 7 + length
        if kind in (1, 4):
            yield pending
            pending = b""


def test_wandb_offline_run_holds_the_scalars_the_config_and_the_final_errors(logged_run):
    from wandb.proto import wandb_internal_pb2

    from tcblran_jax.loggers import wandb_id

    out, rows = logged_run
    logged, config, summary, ids = {}, {}, {}, set()
    for events in sorted((out / "wandb").glob("offline-run-*/run-*.wandb")):  # training, then the final metrics
        ids.add(events.stem.split("-", 1)[1])
        for record in _wandb_records(events):
            entry = wandb_internal_pb2.Record.FromString(record)
            kind = entry.WhichOneof("record_type")
            if kind == "history":
                items = {item.key or "/".join(item.nested_key): json.loads(item.value_json) for item in entry.history.item}
                logged[entry.history.step.num] = items
            elif kind == "run":
                config |= {item.key: json.loads(item.value_json) for item in entry.run.config.update}
            elif kind == "summary":
                summary |= {item.key: json.loads(item.value_json) for item in entry.summary.update}
    assert ids == {wandb_id(str(out))} and wandb_id(str(out)).startswith(out.name[:20])  # one run, its folder's
    assert sorted(logged) == [r["epoch"] for r in rows]
    for row in rows:
        assert logged[row["epoch"]]["loss/seed0"] == pytest.approx(row["loss"][0], rel=1e-12)
        assert logged[row["epoch"]]["lr"] == row["lr"]
    results = json.loads((out / "results.json").read_text())
    assert config["train"] == results["config"]["train"] and config["model"]["name"] == results["config"]["model"]["name"]
    assert summary["test/median"] == pytest.approx(results["evaluation"]["summary"]["median"], rel=1e-12)


def test_two_folders_of_one_name_are_two_wandb_runs(tmp_path):
    from tcblran_jax.loggers import wandb_id

    first, second = wandb_id(str(tmp_path / "a" / "0_pendulum_clean_blran")), wandb_id(str(tmp_path / "b" / "0_pendulum_clean_blran"))
    assert first != second and first.startswith("0_pendulum_clean_blran-") and len(first) <= 64


def test_an_unknown_logger_is_refused_at_composition():
    with pytest.raises(config_lib.ConfigError, match="loggers"):
        config_lib.to_config({"run": {"loggers": ["mlflow"]}})
