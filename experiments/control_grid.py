"""The control grid: train (or reuse) BLRAN, tcBLRAN and tcblran_plus on the three systems, clean
and at 20 dB, in the paper's data regime and the control regime (`+experiment=control_data`), then
run `experiments.control`'s study on each run for both tasks, and write one summary:

    python -m experiments.control_grid out=results/control [control.seeds=3 train=false ...]

Everything resumes: trained runs and finished studies are reused. `control.*` values are those of
`experiments.control`; `train_overrides=[...]` go to the training sweep (`experiments.reproduce`).
`study=[classical_ft,...]` studies only the runs of those controllers (`model.name` or
`experiment`); the other runs' finished studies still spare the oracle and the classical peers,
so two grids can share one folder and run them once.
"""

import experiments  # noqa: F401  (host devices, before JAX starts)

import dataclasses
import os
import subprocess
import sys
import time
from typing import Optional

import hydra
from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf

from experiments.control import ControlSettings, setting
from tcblran_jax.cli import ToolRun, check_choices, invocation, one_line_config_errors, refuse_bad_input
from tcblran_jax.config import ConfigError
from tcblran_studies import control_grid
from tcblran_studies.grid import MODELS, NOISES, SYSTEMS
from tcblran_studies.machine import usable_cores

_CHOICES = {"systems": SYSTEMS, "noises": NOISES, "regimes": control_grid.REGIMES, "tasks": control_grid.TASKS,
            "models": MODELS}


@dataclasses.dataclass
class ControlGridConfig:
    out: str = "results/control"  # OUT/<regime>/runs (training), OUT/<regime>/control (studies), the summary
    systems: list[str] = dataclasses.field(default_factory=lambda: list(SYSTEMS))
    noises: list[str] = dataclasses.field(default_factory=lambda: list(NOISES))
    regimes: list[str] = dataclasses.field(default_factory=lambda: list(control_grid.REGIMES))
    tasks: list[str] = dataclasses.field(default_factory=lambda: list(control_grid.TASKS))
    models: list[str] = dataclasses.field(default_factory=lambda: list(MODELS))  # conf/model options to train
    variants: list[str] = dataclasses.field(default_factory=list)  # conf/experiment variants, each on model=tcblran
    pick: list[str] = dataclasses.field(default_factory=list)  # per cell, `picked`: of these variants' chosen controllers, the one its validation loops favour
    study: list[str] = dataclasses.field(default_factory=list)  # only the runs whose model.name or experiment is one of these (empty: every run found)
    train: bool = True  # false: study only the runs that are already trained
    jobs: Optional[int] = None  # studies at once, each in its own process (None: one per usable core; 1: this process)
    train_overrides: list[str] = dataclasses.field(default_factory=list)  # for experiments.reproduce
    control: ControlSettings = dataclasses.field(default_factory=ControlSettings)
    run: ToolRun = dataclasses.field(default_factory=ToolRun)  # run.debug=true: tracebacks


ConfigStore.instance().store(name="control_grid_schema", node=ControlGridConfig)


def settings_maker(control: ControlSettings):
    """`make(task, train_u_max)`: the study setting of a task from the command's `control` section."""
    return lambda task, u_max: setting(dataclasses.replace(control, task=task), u_max)


def train(cfg, regime: str) -> None:
    """Train (or resume) the regime's runs with `experiments.reproduce`: one sweep of the models, and
    one per variant (on `model=tcblran`; its file names the controller with `model.name`)."""
    regime_experiments = [] if regime == "paper" else [regime]
    sweeps = [([f"model={','.join(cfg.models)}"], regime_experiments)] if cfg.models else []
    sweeps += [(["model=tcblran"], [*regime_experiments, variant]) for variant in cfg.variants]
    for models, named in sweeps:
        extra = [f"+experiment=[{','.join(named)}]"] if named else []
        rc = subprocess.call([sys.executable, "-m", "experiments.reproduce", f"hydra.sweep.dir={cfg.out}/{regime}/runs",
                              f"system={','.join(cfg.systems)}", f"noise={','.join(cfg.noises)}",
                              *models, *extra, *cfg.train_overrides])
        if rc != 0:
            print(f"error: training the {regime} regime failed with exit status {rc}", file=sys.stderr)
            sys.exit(rc)


def check_study_names(cfg, variants) -> None:
    """Refuse, in one line, a `study` name that no run could answer to: neither a model, nor a
    variant, nor the `model.name` or `experiment` of a run already in `out`."""
    if not cfg.study:
        return
    known = {*MODELS, *variants} | {name for regime in control_grid.REGIMES
                                    for run in control_grid.run_configs(cfg.out, regime).values()
                                    for name in control_grid.run_names(run)}
    unknown = [name for name in cfg.study if name not in known]
    if unknown:
        raise ConfigError(f"study={unknown}: no model, variant or run in {cfg.out} has that name; expected some of "
                          f"{sorted(known)}")


def run(cfg) -> str:
    """The command: train what is missing, study every run (those `study` names, where given),
    write the summary; its Markdown."""
    variants = sorted(f[: -len(".yaml")] for f in os.listdir(os.path.join(experiments.CONF_DIR, "experiment")))
    check_choices(cfg, _CHOICES | {"variants": variants, "pick": variants}, may_be_empty=("models", "variants", "pick"))
    if cfg.jobs is not None and cfg.jobs < 1:
        raise ConfigError(f"jobs={cfg.jobs} must be >= 1 (studies at once), or null for one per usable core")
    make_setting = settings_maker(OmegaConf.to_object(cfg.control))
    make_setting(control_grid.TASKS[0], 1.0)  # bad control values are refused before any training
    check_study_names(cfg, variants)
    for regime in cfg.regimes:  # a finished study made with other settings is refused before any training
        runs = control_grid.run_dirs(cfg.out, regime, list(cfg.systems), list(cfg.noises), list(cfg.study))
        for task in cfg.tasks:
            control_grid.check_existing(cfg.out, regime, task, runs, make_setting)
    command = invocation("experiments.control_grid")
    t0 = time.perf_counter()
    for regime in cfg.regimes:
        if cfg.train:
            train(cfg, regime)
        runs = control_grid.run_dirs(cfg.out, regime, list(cfg.systems), list(cfg.noises), list(cfg.study))
        control_grid.run_studies(cfg.out, regime, list(cfg.tasks), runs, make_setting, jobs=cfg.jobs or usable_cores())
    return control_grid.write_summary(cfg.out, command, time.perf_counter() - t0, list(cfg.pick))[1]


@one_line_config_errors
@hydra.main(config_path=experiments.TOOLS_DIR, config_name="control_grid", version_base="1.3")
@refuse_bad_input
def main(cfg) -> None:
    print(run(cfg))


if __name__ == "__main__":
    main()
