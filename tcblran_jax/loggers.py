"""Experiment tracking: the per-epoch metric rows of each chunk, to CSV, TensorBoard or W&B.

`metrics.jsonl` is always written (by the trainer); `run.loggers` adds writers. Each row is one
epoch: `{"epoch", "lr", "<metric>": [one value per seed]}`; writers get the seeds' values and
their median. TensorBoard needs `tensorboardX`, W&B needs `wandb` (both in the `[tracking]` extra).
"""

from __future__ import annotations

import csv
import hashlib
import io
import logging
import math
import os
import statistics

from tcblran_jax import atomic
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
        atomic.write_atomic(self.path, text.getvalue())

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
    """A Weights & Biases run under `wandb/` (`WANDB_DIR`), with the run's recorded config.

    Offline by default (`run.wandb_mode`), so a run never waits on a network or needs an account
    (upload it with `wandb sync`); `online` logs as it goes. The run id is the folder's name and a
    hash of its path, so a resumed run's second segment joins the same W&B run, and two sweeps'
    folders of the same name (`0_pendulum_clean_blran`) stay apart.
    """

    def __init__(self, out_dir: str, previous_rows: list[dict], config: dict | None = None, mode: str = "offline"):
        self.run = _wandb_run(out_dir, config, mode)

    def write(self, rows: list[dict]) -> None:
        for row in rows:
            self.run.log(_scalars(row), step=row["epoch"])

    def close(self) -> None:
        self.run.finish()


def _wandb_run(out_dir: str, config: dict | None, mode: str):
    import wandb

    name = os.path.basename(os.path.abspath(out_dir))
    settings = wandb.Settings(silent=True, console="off", x_disable_stats=True, x_disable_meta=True)
    return wandb.init(mode=str(mode), dir=out_dir, project="tcblran-jax", name=name, id=wandb_id(out_dir),
                      resume="allow", config=config, settings=settings)


def wandb_id(out_dir: str) -> str:
    """A W&B run id for a run folder: its name (W&B allows letters, digits, `-` and `_`) and the
    first 12 hex digits of the SHA-1 of its absolute path, at most 64 characters."""
    path = os.path.abspath(out_dir)
    name = "".join(c if c.isalnum() or c in "-_" else "-" for c in os.path.basename(path))[:51]
    return f"{name}-{hashlib.sha1(path.encode()).hexdigest()[:12]}"


def final_metrics(results: dict) -> dict[str, float]:
    """A finished run's headline numbers as flat scalars: the test error's summary, and each peer's."""
    out = {}
    evaluation = results.get("evaluation")
    if evaluation:
        head = evaluation.get("headline", evaluation["summary"])
        out |= {f"test/{k}": v for k, v in head.items() if isinstance(v, (int, float))}
    for name, peer in results.get("peers", {}).items():
        out |= {f"peer/{name}/{k}": v for k, v in peer["summary"].items() if k in ("mean", "median") and v is not None}
    return out


WRITERS = {"csv": CSVWriter, "tensorboard": TensorBoardWriter, "wandb": WandbWriter}
PACKAGES = {"tensorboard": "tensorboardX", "wandb": "wandb"}  # what each writer imports


def _named(names) -> list[str]:
    """`run.loggers` by name: a `choices.Logger` by its value."""
    return [str(getattr(name, "value", name)) for name in names]


def open_writers(names, out_dir: str, previous_rows: list[dict], config: dict | None = None,
                 wandb_mode: str = "offline") -> list:
    """The writers named in `run.loggers` (besides the always-written jsonl); a missing package is a
    `ConfigError`. W&B gets the recorded `config` and runs in `wandb_mode`."""
    writers = []
    for name in _named(names):
        if name == "jsonl":
            continue
        try:
            extra = {"config": config, "mode": wandb_mode} if name == "wandb" else {}
            writers.append(WRITERS[name](out_dir, previous_rows, **extra))
        except ImportError as err:
            missing = err.name or PACKAGES.get(name, name)
            raise ConfigError(f"run.loggers: {name} needs the package {missing!r}, which cannot be imported: "
                              f"pip install 'tcblran-jax[tracking]'") from None
    return writers


def log_results(names, out_dir: str, results: dict, config: dict | None = None, wandb_mode: str = "offline") -> None:
    """The finished run's headline numbers (`final_metrics`) into the W&B run's summary, where W&B is
    one of `names`; a failure is a warning (the run's own files are written already)."""
    if "wandb" not in _named(names):
        return
    try:
        run = _wandb_run(out_dir, config, wandb_mode)
        run.summary.update(final_metrics(results))
        run.finish()
    except Exception as err:  # a network, an account: the run is complete without it
        logging.getLogger("tcblran_jax").warning("W&B: the final metrics were not logged (%s)", str(err)[:200])
