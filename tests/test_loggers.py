"""Experiment tracking: CSV and TensorBoard writers carry exactly the rows of metrics.jsonl."""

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
                                "run": {"log_every": 5, "loggers": ["jsonl", "csv", "tensorboard"]}})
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


def test_an_unknown_logger_is_refused_at_composition():
    with pytest.raises(config_lib.ConfigError, match="loggers"):
        config_lib.to_config({"run": {"loggers": ["mlflow"]}})
