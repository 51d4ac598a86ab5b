"""Train and evaluate one configuration into one folder:

    python -m experiments.run system=vdp noise=20db model=blran     # one column of the paper's Table I
    python -m experiments.run +debug=small train.epochs=10            # a quick look
    python -m experiments.run hydra.run.dir=RUN run.resume=true       # continue an interrupted run
    python -m experiments.run system=from_file data.path=EPISODES.npz # your own data

Writes results.json, metrics.jsonl, checkpoints/, config.yaml, the error_vs_time figure and Hydra's
.hydra/ into the folder (default outputs/SYSTEM_NOISE_MODEL/TIME); docs/usage.md has every option.
"""

# Kept short: all logic lives in `tcblran_jax.run`. Hydra writes nothing into the folder before the
# run owns it (conf/config.yaml: no `hydra.output_subdir`, a job log opened at its first line); the
# run writes Hydra's record `.hydra/` itself once the folder is its own, so a refused process
# changes nothing there.

import experiments  # noqa: F401  (host devices, before JAX starts)

import copy
import dataclasses
import logging
import os

import hydra
import jax
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf, read_write

from tcblran_jax import atomic
from tcblran_jax import config as config_lib
from tcblran_jax import folder as folder_lib
from tcblran_jax import run as run_lib
from tcblran_jax.cli import BAD_INPUT, one_line_config_errors, refuse_bad_input

config_lib.register()

FIGURE = "error_vs_time"  # the run's figure: FIGURE.png and FIGURE.pdf
RECORD = ".hydra"  # Hydra's record of the job, as Hydra names it


def concurrent_jobs(launcher) -> int | None:
    """How many jobs `launcher` runs at once on one machine: joblib's `n_jobs` (-1: one per core), or
    the cores over the CPUs a Ray task asks for; None for a launcher that runs one job at a time."""
    if launcher.get("n_jobs"):
        return experiments.usable_cores() if launcher.n_jobs < 0 else launcher.n_jobs
    if launcher.get("ray") is not None:
        return max(1, experiments.usable_cores() // launcher.ray.remote.get("num_cpus", 1))
    return None


def share_cores(cfg: config_lib.Config) -> config_lib.Config:
    """Under a launcher that runs several jobs at once, a job's seed mesh gets its share of the host
    devices (unless `run.devices` says otherwise)."""
    jobs = concurrent_jobs(HydraConfig.get().launcher)
    if cfg.run.devices is not None or not jobs:
        return cfg
    devices = max(1, jax.local_device_count() // jobs)
    return dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, devices=devices))


@refuse_bad_input
def task(cfg) -> None:
    """Train and evaluate one composed config into Hydra's output folder (also `experiments.reproduce`'s jobs).
    A refused run removes the folder Hydra made for it, if it made one: a refused process leaves nothing."""
    out_dir = HydraConfig.get().runtime.output_dir  # hydra.run.dir, or the sweep's subdir
    made_here = folder_lib.is_new_and_empty(out_dir, experiments.STARTED_AT)
    try:
        record = hydra_record(cfg)
        typed = share_cores(config_lib.validate(config_lib.to_config(cfg)))
        own = (f"{FIGURE}.png", f"{FIGURE}.pdf", RECORD, *job_log(out_dir))
        run_lib.train_and_evaluate(typed, out_dir, figures=error_vs_time, started=experiments.STARTED, own=own,
                                   on_claim=lambda folder: write_record(record, folder))
    except BAD_INPUT:
        if made_here:
            folder_lib.remove_left_behind(out_dir)
        raise
    logging.getLogger("tcblran_jax").info("wrote %s", out_dir)


def hydra_record(task_cfg) -> dict[str, str]:
    """Hydra's record of this job, `{file: text}`, as Hydra writes it into `.hydra/`: the task's
    config, Hydra's own (saying `output_subdir: .hydra`, where it is) and the task's overrides."""
    hydra_cfg = copy.deepcopy(HydraConfig.instance().cfg)
    with read_write(hydra_cfg.hydra):
        hydra_cfg.hydra.output_subdir = RECORD
    return {"config.yaml": OmegaConf.to_yaml(task_cfg), "hydra.yaml": OmegaConf.to_yaml(hydra_cfg),
            "overrides.yaml": OmegaConf.to_yaml(hydra_cfg.hydra.overrides.task)}


def write_record(record: dict[str, str], out_dir: str) -> None:
    """Write `hydra_record`'s files into `out_dir/.hydra/` (once the run owns the folder)."""
    for name, text in record.items():
        atomic.write_atomic(os.path.join(out_dir, RECORD, name), text)


def job_log(out_dir: str) -> tuple[str, ...]:
    """The name of Hydra's job log where it goes into `out_dir` (`run.log`); none otherwise."""
    path = OmegaConf.select(HydraConfig.get(), "job_logging.handlers.file.filename", default=None)
    if path is None or os.path.dirname(os.path.abspath(path)) != os.path.abspath(out_dir):
        return ()
    return (os.path.basename(path),)


def error_vs_time(results: dict, out_dir: str) -> None:
    """The run's figure: the error against time, per seed and for the ensemble."""
    from tcblran_studies import plots  # matplotlib on first use: a refused run does not spend its second

    plots.run_error_vs_time(results, os.path.join(out_dir, FIGURE))


main = one_line_config_errors(hydra.main(config_path=experiments.CONF_DIR, config_name="config", version_base="1.3")(task))

if __name__ == "__main__":
    main()
