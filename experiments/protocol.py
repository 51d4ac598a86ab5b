"""The fidelity protocol, end to end and resumable (docs/fidelity.md):

    python -m experiments.protocol [--out results/protocol] [--systems ...] [OVERRIDES...]

1. selection: every candidate of `tcblran_studies.protocol.CANDIDATES`, data seeds 0-4, both
   regimes, scored on validation trajectories only;
2. the written rule chooses the configuration (per system for the stability radius);
3. report: BLRAN, tcBLRAN and the chosen configuration on data seeds 5-9, both regimes, test split.

Writes `OUT/protocol.json` and `OUT/protocol.md`. Finished sweeps are skipped and a sweep that
was cut resumes from its checkpoints, so rerunning the command continues it. Hydra overrides
pass through to every run (e.g. `train.seeds=5`).
"""

import experiments  # noqa: F401

import argparse
import shlex
import sys

from tcblran_jax.cli import refuse_bad_input
from tcblran_jax.config import ConfigError
from tcblran_studies import protocol
from tcblran_studies.grid import NOISES, SYSTEMS


def _ints(text: str, flag: str) -> tuple[int, ...]:
    """A comma list of data seeds; anything else is refused in one line."""
    try:
        return tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise ConfigError(f"{flag}={text!r}: a comma list of integer data seeds, e.g. 0,1,2,3,4") from None


@refuse_bad_input
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="results/protocol")
    parser.add_argument("--systems", default=",".join(SYSTEMS))
    parser.add_argument("--noises", default=",".join(NOISES))
    parser.add_argument("--select-seeds", default=",".join(map(str, protocol.SELECT_SEEDS)))
    parser.add_argument("--report-seeds", default=",".join(map(str, protocol.REPORT_SEEDS)))
    parser.add_argument("--stop-after-selection", action="store_true", help="choose, but do not run the report")
    args, overrides = parser.parse_known_args(argv)
    systems, noises = args.systems.split(","), args.noises.split(",")
    select, report_seeds = _ints(args.select_seeds, "--select-seeds"), _ints(args.report_seeds, "--report-seeds")
    protocol.check_seeds(select, report_seeds)
    unknown = sorted(set(systems) - set(SYSTEMS)) + sorted(set(noises) - set(NOISES))
    if unknown:
        raise ConfigError(f"unknown system or noise {unknown}; choose from {list(SYSTEMS)} and {list(NOISES)}")
    command = "python -m experiments.protocol " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    candidates = {name: protocol.model_overrides(name, systems) for name in protocol.CANDIDATES}
    protocol.run_sweeps(args.out, "select", candidates, systems, noises, select, "validation", overrides)
    scores = protocol.selection_scores(protocol.read_stage(args.out, "select"))
    choice = protocol.choose(scores)
    table = {}
    if not args.stop_after_selection:
        configs = protocol.report_configs(choice, systems)
        protocol.record_choice(args.out, configs["chosen"])
        protocol.run_sweeps(args.out, "report", configs, systems, noises, report_seeds, "test", overrides)
        table = protocol.report_table(protocol.read_stage(args.out, "report"))
    print(protocol.write(args.out, choice, scores, table, command, select, report_seeds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
