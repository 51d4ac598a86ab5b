"""Which run a folder, a checkpoint or a results record belongs to: the fingerprint of what the
numbers depend on, and the tests of whether a record is this run's, a shorter one of it
(`run.extend`), or one this project wrote at all."""

from __future__ import annotations

import hashlib
import json

from tcblran_jax import config as config_lib
from tcblran_jax import files as files_lib


def data_digest(cfg: config_lib.Config) -> str | None:
    """The SHA-256 of a from_file run's data file (the config names only its path); None otherwise."""
    return files_lib.file_digest(cfg.data.path) if cfg.system.name == "from_file" else None


def fingerprint(cfg: config_lib.Config, digest: str | None = None) -> str:
    """A hash of what the numbers depend on: the recorded config (not `run`) and the data file's digest."""
    return record_hash(config_lib.recorded(cfg), digest)


def record_hash(recorded: dict, digest: str | None) -> str:
    """The fingerprint of a recorded config on data of `digest`."""
    text = json.dumps(recorded, sort_keys=True) + ("" if digest is None else digest)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def same_run(cfg: config_lib.Config, digest: str | None, record: dict) -> bool:
    """Whether a run's `record` (its `fingerprint` and recorded `config`) is `cfg`'s on the same data.

    A run made before some config fields existed recorded a config without them, so its
    fingerprint differs. It is still this run when its recorded config, completed with today's
    defaults, is `cfg`'s, and still hashes to its fingerprint with today's data digest (the data
    file is unchanged). This holds because a new field's default keeps the earlier behaviour.
    """
    if record["fingerprint"] == fingerprint(cfg, digest):
        return True
    before = _completed(record, digest)
    return before is not None and before == config_lib.recorded(cfg)


def _completed(record: dict, digest: str | None) -> dict | None:
    """A run `record`'s recorded config completed with today's defaults, where it hashes to the
    record's fingerprint on data `digest` (the project wrote it, on this data); else None."""
    old = record.get("config")
    if not isinstance(old, dict) or record_hash(old, digest) != record.get("fingerprint"):
        return None
    try:
        return config_lib.recorded(config_lib.from_record(old))
    except (config_lib.ConfigError, ValueError, TypeError):
        return None


LENGTH = ("epochs", "steps")  # the train fields `run.extend` may lengthen


def continues(cfg: config_lib.Config, digest: str | None, record: dict) -> bool:
    """Whether a run's `record` is `cfg`'s but trained shorter (`run.extend`): its recorded config
    (hashing to its fingerprint on the same data) differs from `cfg`'s only in `train.epochs` or
    `train.steps`, each at most `cfg`'s."""
    before, now = _completed(record, digest), config_lib.recorded(cfg)
    if before is None:
        return False
    lengths = [(before["train"].pop(k), now["train"].pop(k)) for k in LENGTH]
    shorter = all(a == b or (a is not None and b is not None and a <= b) for a, b in lengths)
    return before == now and shorter


def accepts(cfg: config_lib.Config, digest: str | None):
    """The test of whether a run or checkpoint `record` is one this run continues: `cfg`'s own
    (`same_run`), or with `run.extend` a shorter one of it (`continues`)."""
    return lambda record: same_run(cfg, digest, record) or (cfg.run.extend and continues(cfg, digest, record))


def written_by_project(record) -> bool:
    """Whether a results `record` is one this project wrote: its fingerprint is the hash of the
    config and data digest it records."""
    try:
        return record["fingerprint"] == record_hash(record["config"], record["data"].get("sha256"))
    except (KeyError, TypeError, AttributeError):
        return False
