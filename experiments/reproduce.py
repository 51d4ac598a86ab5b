"""Reproduce the paper's grid: `python -m experiments.reproduce [--out results] [OVERRIDES...]`.

Runs (or reuses: every run resumes from its checkpoints) 3 systems x {clean, 20 dB} x {BLRAN,
tcBLRAN} through a Hydra multirun of `experiments.run`, then writes `summary.json`,
`summary.md` and the figures. Hydra overrides pass through, e.g. `hydra/launcher=joblib` to run
the grid in parallel, `+experiment=NAME` for a named variant (`conf/experiment/NAME.yaml`), or
`+debug=small train.epochs=5` for a quick look.
"""

import experiments  # noqa: F401

import argparse
import shlex
import subprocess
import sys
import time

from tcblran_studies import grid, report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="results", help="output folder (runs/, summary.*, figures/)")
    parser.add_argument("--systems", default=",".join(grid.SYSTEMS))
    parser.add_argument("--noises", default=",".join(grid.NOISES))
    parser.add_argument("--models", default=",".join(grid.PAPER_MODELS))
    parser.add_argument("--report-only", action="store_true", help="only aggregate finished runs")
    args, overrides = parser.parse_known_args(argv)
    command = "python -m experiments.reproduce " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    t0 = time.perf_counter()
    if not args.report_only:
        sweep = [
            sys.executable, "-m", "experiments.run", "-m",
            f"system={args.systems}", f"noise={args.noises}", f"model={args.models}",
            "run.resume=true", f"hydra.sweep.dir={args.out}/runs",
            "hydra.sweep.subdir='${system.name}_${noise_label:${noise.snr_db}}_${model.name}'", *overrides,
        ]
        rc = subprocess.call(sweep)
        if rc != 0:
            print(f"error: the sweep failed with exit status {rc}", file=sys.stderr)
            return rc
    wall_s = time.perf_counter() - t0
    if args.report_only:  # keep the wall time and command of the run that trained the grid
        previous = report.previous_summary(args.out)
        wall_s, command = previous.get("wall_s"), previous.get("command", command)
    targets = tuple(o.partition("=")[2] for o in overrides if o.lstrip("+").startswith("system._target_="))
    summary = report.write_report(args.out, wall_s=wall_s, command=command, allowed_targets=targets)
    print(open(f"{args.out}/summary.md").read())
    print(f"wrote {args.out}/summary.json, {args.out}/summary.md and {len(summary['figures'])} figure files")
    return 0


if __name__ == "__main__":
    sys.exit(main())
