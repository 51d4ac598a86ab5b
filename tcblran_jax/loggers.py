"""Experiment tracking: the per-epoch metric rows of each chunk, to CSV, TensorBoard or W&B.

`metrics.jsonl` is always written (by the trainer); `run.loggers` adds writers. Each row is one
epoch: `{"epoch", "lr", "<metric>": [one value per seed]}`; writers get the seeds' values and
their median. TensorBoard needs `tensorboardX`, W&B needs `wandb` (both in the `[tracking]` extra).
"""

from __future__ import annotations

import csv
import io
import math
import os
import statistics

from tcblran_jax import checkpoint as ckpt_lib
from tcblran_jax.config import ConfigError

CSV_FILE, TENSORBOARD_DIR, WANDB_DIR = "metrics.csv", "tensorboard", "wandb"  # wandb names its own folder
OUTPUTS = (CSV_FILE, TENSORBOARD_DIR, WANDB_DIR)  # what the writers put in a run folder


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
        self.path = os.path.join(out_dir, CSV_FILE)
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

        self.writer = SummaryWriter(os.path.join(out_dir, TENSORBOARD_DIR))

    def write(self, rows: list[dict]) -> None:
        for row in rows:
            for tag, value in _scalars(row).items():
                self.writer.add_scalar(tag, value, row["epoch"])
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


class WandbWriter:
    """A Weights & Biases run in offline mode under `wandb/` (`WANDB_DIR`; upload it with `wandb sync`).

    Offline, so a run never waits on a network or needs an account; the run id is the folder's name,
    so a resumed run's second offline segment syncs into the same W&B run.
    """

    def __init__(self, out_dir: str, previous_rows: list[dict]):
        import wandb

        name = os.path.basename(os.path.abspath(out_dir))
        settings = wandb.Settings(silent=True, console="off", x_disable_stats=True, x_disable_meta=True)
        self.run = wandb.init(mode="offline", dir=out_dir, project="tcblran-jax", name=name,
                              id=_wandb_id(name), resume="allow", settings=settings)

    def write(self, rows: list[dict]) -> None:
        for row in rows:
            self.run.log(_scalars(row), step=row["epoch"])

    def close(self) -> None:
        self.run.finish()


def _wandb_id(name: str) -> str:
    """A W&B run id from a folder name (W&B allows letters, digits, `-` and `_`, at most 64)."""
    return "".join(c if c.isalnum() or c in "-_" else "-" for c in name)[:64]


WRITERS = {"csv": CSVWriter, "tensorboard": TensorBoardWriter, "wandb": WandbWriter}
PACKAGES = {"tensorboard": "tensorboardX", "wandb": "wandb"}  # what each writer imports


def open_writers(names, out_dir: str, previous_rows: list[dict]) -> list:
    """The writers named in `run.loggers` (besides the always-written jsonl); a missing package is a `ConfigError`."""
    writers = []
    for name in names:
        name = str(getattr(name, "value", name))  # a `choices.Logger` by its value
        if name == "jsonl":
            continue
        try:
            writers.append(WRITERS[name](out_dir, previous_rows))
        except ImportError as err:
            missing = err.name or PACKAGES.get(name, name)
            raise ConfigError(f"run.loggers: {name} needs the package {missing!r}, which cannot be imported: "
                              f"pip install 'tcblran-jax[tracking]'") from None
    return writers
