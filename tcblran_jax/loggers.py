"""Experiment tracking: the per-epoch metric rows of each chunk, to CSV or TensorBoard.

`metrics.jsonl` is always written (by the trainer); `run.loggers` adds writers. Each row is one
epoch: `{"epoch", "lr", "<metric>": [one value per seed]}`; writers get the seeds' values and
their median. TensorBoard needs `tensorboardX` (the `[tracking]` extra).
"""

from __future__ import annotations

import csv
import io
import math
import os
import statistics

from tcblran_jax import checkpoint as ckpt_lib
from tcblran_jax.config import ConfigError


def _scalars(row: dict) -> dict[str, float]:
    """A row as flat scalars: `lr`, `<metric>/median` and `<metric>/seed<s>` (NaN for a non-finite value)."""
    out = {"lr": row["lr"]}
    for key, values in row.items():
        if isinstance(values, list):
            numbers = [math.nan if v is None else v for v in values]
            finite = [v for v in numbers if math.isfinite(v)]
            out[f"{key}/median"] = statistics.median(finite) if finite else math.nan
            out |= {f"{key}/seed{s}": v for s, v in enumerate(numbers)}
    return out


class CSVWriter:
    """`metrics.csv`: one line per epoch, rewritten atomically each chunk (a resume drops later epochs)."""

    def __init__(self, out_dir: str, previous_rows: list[dict]):
        self.path = os.path.join(out_dir, "metrics.csv")
        self.rows = list(previous_rows)

    def write(self, rows: list[dict]) -> None:
        self.rows += rows
        table = [{"epoch": r["epoch"]} | _scalars(r) for r in self.rows]
        text = io.StringIO()
        writer = csv.DictWriter(text, fieldnames=list(table[0]), lineterminator="\n")
        writer.writeheader()
        writer.writerows(table)
        ckpt_lib.write_atomic(self.path, text.getvalue())

    def close(self) -> None:
        pass


class TensorBoardWriter:
    """TensorBoard event files in `tensorboard/` (through tensorboardX)."""

    def __init__(self, out_dir: str, previous_rows: list[dict]):
        from tensorboardX import SummaryWriter

        self.writer = SummaryWriter(os.path.join(out_dir, "tensorboard"))

    def write(self, rows: list[dict]) -> None:
        for row in rows:
            for tag, value in _scalars(row).items():
                self.writer.add_scalar(tag, value, row["epoch"])
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


WRITERS = {"csv": CSVWriter, "tensorboard": TensorBoardWriter}


def open_writers(names, out_dir: str, previous_rows: list[dict]) -> list:
    """The writers named in `run.loggers` (besides the always-written jsonl); a missing package is a `ConfigError`."""
    writers = []
    for name in names:
        if name == "jsonl":
            continue
        try:
            writers.append(WRITERS[name](out_dir, previous_rows))
        except ImportError as err:
            raise ConfigError(f"run.loggers: {name!r} needs {err.name!r}: pip install 'tcblran-jax[tracking]'") from None
    return writers
