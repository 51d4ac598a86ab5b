"""Gauss-Newton iterations per control step against closed-loop quality, on validation trajectories:

    python -m experiments.control_iterations --out results/control/iterations RUN [RUN ...]

Each RUN is a finished run's folder; every controller of the control study (oracle, the peers, the
run's model per seed) runs both tasks at each `--iterations` count, from the first `--num-ics`
initial states of the run's validation trajectories. Writes `OUT.json` and `OUT.md`.
"""

import experiments  # noqa: F401  (host devices, before JAX starts)

import argparse
import shlex
import sys

from tcblran_jax.cli import refuse_bad_input
from tcblran_jax.config import ConfigError
from tcblran_studies import control_iterations


@refuse_bad_input
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="results/control/iterations", help="output path without extension")
    parser.add_argument("--iterations", default="1,2,3,5", help="comma-separated counts, the largest the reference")
    parser.add_argument("--num-ics", type=int, default=10)
    parser.add_argument("--seeds", type=int, default=3, help="model seeds controlled one by one")
    parser.add_argument("runs", nargs="+")
    args = parser.parse_args(argv)
    try:
        counts = sorted({int(c) for c in args.iterations.split(",")})
    except ValueError:
        raise ConfigError(f"--iterations={args.iterations!r}: expected comma-separated integers") from None
    if len(counts) < 2 or counts[0] < 1:
        raise ConfigError(f"--iterations={args.iterations!r}: expected two or more counts >= 1")
    rows = control_iterations.measure(args.runs, counts, num_ics=args.num_ics, seeds=args.seeds)
    command = "python -m experiments.control_iterations " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    print(control_iterations.write(args.out, rows, command))
    return 0


if __name__ == "__main__":
    sys.exit(main())
