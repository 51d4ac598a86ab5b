"""The control grid: train (or reuse) BLRAN, tcBLRAN and tcblran_plus on the three systems, clean
and at 20 dB, in the paper's data regime and the control regime (`+experiment=control_data`), then
run `experiments.control`'s study on each run for both tasks, and write one summary:

    python -m experiments.control_grid --out results/control [control.num_ics=10 ...]

Everything resumes: trained runs and finished studies are reused. `control.*` overrides are
those of `experiments.control`; any other override goes to the training sweep.
"""

import experiments  # noqa: F401

import argparse
import pathlib
import shlex
import subprocess
import sys
import time

from omegaconf import OmegaConf

from experiments.control import ControlSettings, setting
from tcblran_studies import control_grid
from tcblran_studies.grid import MODELS, NOISES, SYSTEMS


def settings_maker(overrides: list[str]):
    """`make(task, train_u_max)`: the study setting of a task from the `control.*` overrides."""
    base = OmegaConf.merge(OmegaConf.structured(ControlSettings),
                           OmegaConf.from_dotlist([o.removeprefix("control.") for o in overrides]))
    return lambda task, u_max: setting(OmegaConf.to_object(OmegaConf.merge(base, {"task": task})), u_max)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="results/control")
    parser.add_argument("--systems", default=",".join(SYSTEMS))
    parser.add_argument("--noises", default=",".join(NOISES))
    parser.add_argument("--regimes", default=",".join(control_grid.REGIMES))
    parser.add_argument("--tasks", default=",".join(control_grid.TASKS))
    parser.add_argument("--no-train", action="store_true", help="only study runs that are already trained")
    args, overrides = parser.parse_known_args(argv)
    command = "python -m experiments.control_grid " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    control_overrides = [o for o in overrides if o.startswith("control.")]
    train_overrides = [o for o in overrides if not o.startswith("control.")]
    make_setting = settings_maker(control_overrides)
    t0 = time.perf_counter()
    for regime in args.regimes.split(","):
        if not args.no_train:
            extra = [] if regime == "paper" else [f"+experiment={regime}"]
            rc = subprocess.call([sys.executable, "-m", "experiments.reproduce", "--out", f"{args.out}/{regime}",
                                  f"--systems={args.systems}", f"--noises={args.noises}", f"--models={','.join(MODELS)}",
                                  *extra, *train_overrides])
            if rc != 0:
                print(f"error: training the {regime} regime failed with exit status {rc}", file=sys.stderr)
                return rc
        runs = control_grid.run_dirs(args.out, regime, args.systems.split(","), args.noises.split(","))
        for task in args.tasks.split(","):
            control_grid.run_studies(args.out, regime, task, runs, make_setting)
    control_grid.write_summary(args.out, command, time.perf_counter() - t0)
    print(pathlib.Path(args.out, "control_summary.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
