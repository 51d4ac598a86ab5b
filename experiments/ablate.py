"""Choose evaluation-time options on validation data, then score them once on the test set:

    python -m experiments.ablate [--out results] [--compare NAME=DIR ...]

Reads the finished grid in `results/runs/` (from `experiments.reproduce`) and writes
`results/ablation.json` and `results/ablation.md`. `--compare` adds, on validation data only, grids
retrained with a training option (each already ablated with `--out DIR`), e.g.
`python -m experiments.reproduce --out results/option_stab --models tcblran +experiment=stab`.
"""

import experiments  # noqa: F401

import argparse
import os
import sys

from tcblran_jax.cli import refuse_bad_input
from tcblran_studies import ablation, report


@refuse_bad_input
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="results")
    parser.add_argument("--compare", nargs="*", default=[], metavar="NAME=DIR",
                        help="also compare retrained option grids (each ablated first) on validation")
    parser.add_argument("--allow-target", action="append", default=[], metavar="MODULE.FACTORY",
                        help="a system._target_ the runs may name that this command may import (code it runs)")
    args = parser.parse_args(argv)
    runs = report.load_runs(os.path.join(args.out, "runs"))
    if not runs:
        print(f"error: no finished runs in {args.out}/runs; run experiments.reproduce first", file=sys.stderr)
        return 2
    compare = dict(item.partition("=")[::2] for item in args.compare)
    print(ablation.write_report(args.out, runs, compare, allowed_targets=tuple(args.allow_target)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
