"""Model-predictive control of the true plant with a finished run's model, against the classical
Koopman MPCs, the true-model MPC and no control:

    python -m experiments.control run_dir=RUN control=track      # or control=regulate

Writes `control.json`, `control.md` and the `closed_loop` figure into `out` (default
`RUN/control_TASK`). Every `control.*` value is a setting of `ControlSettings` below.
"""

import experiments  # noqa: F401  (host devices, before JAX starts)

import dataclasses
import logging
import os
from typing import Optional

import hydra
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, OmegaConf

from tcblran_jax import folder, loading
from tcblran_jax.cli import ToolRun, check_counts, one_line_config_errors, refuse_bad_input
from tcblran_jax.config import ConfigError
from tcblran_jax.choices import Split
from tcblran_jax.control import MPC, Solver, Task
from tcblran_studies import control as study_lib
from tcblran_studies import control_report
from tcblran_studies.control_choice import Choice

log = logging.getLogger("tcblran_jax")
_MPC = {f.name: f.default for f in dataclasses.fields(MPC)}  # the controller's defaults, one source


@dataclasses.dataclass
class ControlSettings:
    task: Task = Task.track
    horizon: int = _MPC["horizon"]
    u_max: Optional[float] = None  # None: the run's training range, system.u_max
    tracking_weight: float = _MPC["tracking_weight"]
    effort_weight: float = _MPC["effort_weight"]
    rate_weight: float = _MPC["rate_weight"]
    iterations: int = _MPC["iterations"]
    solver: Solver = _MPC["solver"]
    qp_iterations: int = _MPC["qp_iterations"]
    disturbance_gain: float = _MPC["disturbance_gain"]  # offset-free MPC (0: off; 1: DMC's bias update)
    snr_db: Optional[float] = None  # measurement noise of the plant; None: clean
    split: Split = Split.test  # the run's trajectories that give initial states and references
    num_ics: Optional[int] = None  # the first N initial states of the split (None: all 30)
    steps: Optional[int] = None  # control steps (None: the test trajectories' length)
    seeds: Optional[int] = None  # the first S model seeds controlled one by one (None: all)
    choose: bool = False  # per seed, the blend of its initial and trained parameters that controls the validation states best
    choose_blend: list[float] = dataclasses.field(default_factory=lambda: list(Choice.blend))  # 0: initial, 1: trained
    choose_ics: int = Choice.ics  # the validation split's last N initial states choose (docs/method.md §16)


@dataclasses.dataclass
class ControlCommand:
    run_dir: str = MISSING  # a finished run's folder
    control: ControlSettings = dataclasses.field(default_factory=ControlSettings)
    out: Optional[str] = None  # default run_dir/control_TASK
    allow_target: list[str] = dataclasses.field(default_factory=list)  # system._target_s trusted to import
    run: ToolRun = dataclasses.field(default_factory=ToolRun)  # run.debug=true: tracebacks


ConfigStore.instance().store(name="control_schema", node=ControlCommand)


def setting(c: ControlSettings, train_u_max: float) -> study_lib.Setting:
    """The study's setting from the command's `control` section."""
    check_counts(c, ("num_ics", "steps", "seeds"), prefix="control.", null_means="all")
    mpc = MPC(**{k: getattr(c, k) for k in _MPC if k != "u_max"}, u_max=train_u_max if c.u_max is None else c.u_max)
    choice = Choice(tuple(c.choose_blend), c.choose_ics) if c.choose else None
    return study_lib.Setting(Task(c.task), mpc, snr_db=c.snr_db, num_ics=c.num_ics, steps=c.steps, seeds=c.seeds,
                             split=Split(c.split), choice=choice)


def run(cfg) -> tuple[list[str], str]:
    """The command: study `cfg.run_dir` on `cfg.control` and write its files; the paths written and
    the study's Markdown."""
    if OmegaConf.is_missing(cfg, "run_dir"):
        raise ConfigError("missing argument run_dir=...")
    results = loading.read_results(cfg.run_dir)
    default = os.path.join(cfg.run_dir, f"control_{cfg.control.task}")  # the one place in a run folder it may write
    out = cfg.out or default
    folder.check_output(os.path.join(out, control_report.RESULTS), (os.path.join(cfg.run_dir, loading.RESULTS),),
                        default=os.path.join(default, control_report.RESULTS))
    s = setting(cfg.control, float(results["config"]["system"]["u_max"]))
    study, trajectories, reference = study_lib.study(cfg.run_dir, s, tuple(cfg.allow_target))
    return control_report.write_study(out, study, trajectories, reference)


@one_line_config_errors
@hydra.main(config_path=experiments.TOOLS_DIR, config_name="control_command", version_base="1.3")
@refuse_bad_input
def main(cfg) -> None:
    paths, text = run(cfg)
    print(text)
    log.info("wrote %s", ", ".join(paths))


if __name__ == "__main__":
    main()
