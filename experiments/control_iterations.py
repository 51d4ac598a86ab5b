"""Gauss-Newton iterations per control step against closed-loop quality, on validation trajectories:

    python -m experiments.control_iterations 'runs=[RUN,RUN]' out=results/control/iterations

Each RUN is a finished run's folder; every controller of the control study (oracle, the peers, the
run's model per seed) runs both tasks at each count of `iterations`, from the first `num_ics`
initial states of the run's validation trajectory. Writes `OUT.json` and `OUT.md`.
"""

import experiments  # noqa: F401  (host devices, before JAX starts)

import dataclasses

import hydra
from hydra.core.config_store import ConfigStore

from tcblran_jax.cli import ToolRun, check_counts, invocation, one_line_config_errors, refuse_bad_input
from tcblran_jax.config import ConfigError
from tcblran_studies import control_iterations


@dataclasses.dataclass
class ControlIterationsConfig:
    runs: list[str] = dataclasses.field(default_factory=list)  # finished runs' folders
    out: str = "results/control/iterations"  # output path without extension
    iterations: list[int] = dataclasses.field(default_factory=lambda: [1, 2, 3, 5])  # the largest: the reference
    num_ics: int = 10
    seeds: int = 3  # model seeds controlled one by one
    run: ToolRun = dataclasses.field(default_factory=ToolRun)  # run.debug=true: tracebacks


ConfigStore.instance().store(name="control_iterations_schema", node=ControlIterationsConfig)


def run(cfg) -> str:
    """The command: measure `cfg.runs` and write the report; its Markdown."""
    if not cfg.runs:
        raise ConfigError("missing argument runs=[RUN,...]")
    counts = sorted(set(cfg.iterations))
    if len(counts) < 2 or counts[0] < 1:
        raise ConfigError(f"iterations={list(cfg.iterations)}: expected two or more counts >= 1")
    check_counts(cfg, ("num_ics", "seeds"))
    rows = control_iterations.measure(list(cfg.runs), counts, num_ics=cfg.num_ics, seeds=cfg.seeds)
    command = invocation("experiments.control_iterations")
    return control_iterations.write(cfg.out, rows, command)


@one_line_config_errors
@hydra.main(config_path=experiments.TOOLS_DIR, config_name="control_iterations", version_base="1.3")
@refuse_bad_input
def main(cfg) -> None:
    print(run(cfg))


if __name__ == "__main__":
    main()
