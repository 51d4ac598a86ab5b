"""The fidelity protocol, end to end and resumable (docs/fidelity.md):

    python -m experiments.protocol [out=results/protocol] [systems=[pendulum,duffing]] [...]

1. selection: every candidate of `tcblran_studies.protocol.CANDIDATES`, data seeds 0-4, both
   regimes, scored on validation trajectories only;
2. the written rule chooses the configuration (per system for the stability radius);
3. report: BLRAN, tcBLRAN and the chosen configuration on data seeds 5-9, both regimes, test split.

Writes `OUT/protocol.json` and `OUT/protocol.md`. Finished sweeps are skipped and a sweep that
was cut resumes from its checkpoints, so rerunning the command continues it.
`train_overrides=[...]` pass to every run (e.g. `'train_overrides=["train.seeds=5"]'`).
"""

import experiments  # noqa: F401

import dataclasses

import hydra
from hydra.core.config_store import ConfigStore

from tcblran_jax.cli import ToolRun, check_choices, invocation, one_line_config_errors, refuse_bad_input
from tcblran_studies import protocol
from tcblran_studies.grid import NOISES, SYSTEMS


@dataclasses.dataclass
class ProtocolConfig:
    out: str = "results/protocol"
    systems: list[str] = dataclasses.field(default_factory=lambda: list(SYSTEMS))
    noises: list[str] = dataclasses.field(default_factory=lambda: list(NOISES))
    select_seeds: list[int] = dataclasses.field(default_factory=lambda: list(protocol.SELECT_SEEDS))
    report_seeds: list[int] = dataclasses.field(default_factory=lambda: list(protocol.REPORT_SEEDS))
    stop_after_selection: bool = False  # choose, but do not run the report
    train_overrides: list[str] = dataclasses.field(default_factory=list)  # Hydra overrides of every run
    run: ToolRun = dataclasses.field(default_factory=ToolRun)  # run.debug=true: tracebacks


ConfigStore.instance().store(name="protocol_schema", node=ProtocolConfig)


@one_line_config_errors
@hydra.main(config_path=experiments.TOOLS_DIR, config_name="protocol", version_base="1.3")
@refuse_bad_input
def main(cfg) -> None:
    systems, noises, overrides = list(cfg.systems), list(cfg.noises), list(cfg.train_overrides)
    select, report_seeds = tuple(cfg.select_seeds), tuple(cfg.report_seeds)
    protocol.check_seeds(select, report_seeds)
    check_choices(cfg, {"systems": SYSTEMS, "noises": NOISES})
    command = invocation("experiments.protocol")
    candidates = {name: protocol.model_overrides(name, systems) for name in protocol.CANDIDATES}
    protocol.run_sweeps(cfg.out, "select", candidates, systems, noises, select, "validation", overrides)
    scores = protocol.selection_scores(protocol.read_stage(cfg.out, "select"))
    choice = protocol.choose(scores)
    table = {}
    if not cfg.stop_after_selection:
        configs = protocol.report_configs(choice, systems)
        protocol.record_choice(cfg.out, configs["chosen"])
        protocol.run_sweeps(cfg.out, "report", configs, systems, noises, report_seeds, "test", overrides)
        table = protocol.report_table(protocol.read_stage(cfg.out, "report"))
    print(protocol.write(cfg.out, choice, scores, table, command, select, report_seeds))


if __name__ == "__main__":
    main()
