"""Compare grids over several data seeds, on validation, and report their test scores once:

    python -m experiments.data_seeds --out results/data_seeds GRID [GRID ...]

Each GRID is a folder from `experiments.reproduce` (with `runs/`); runs are grouped by setting,
variant and `data.seed`. Writes `OUT.json` and `OUT.md`: the validation medians (what an option
is chosen on), the test errors of BLRAN, tcBLRAN, tcblran_plus and every peer, with their
spread over data seeds, and the training time. Tables mark cells with other than 3 data seeds.
"""

import experiments  # noqa: F401

import argparse
import sys

from tcblran_jax.cli import refuse_bad_input
from tcblran_studies import data_seeds


@refuse_bad_input
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="results/data_seeds", help="output path without extension")
    parser.add_argument("grids", nargs="+", help="grid folders, each with runs/")
    parser.add_argument("--allow-target", action="append", default=[], metavar="MODULE.FACTORY",
                        help="a system._target_ the runs may name that this command may import (code it runs)")
    args = parser.parse_args(argv)
    runs = data_seeds.collect(args.grids)
    if not runs:
        print(f"error: no finished runs under {args.grids}", file=sys.stderr)
        return 2
    print(data_seeds.write_report(args.out, args.grids, runs, allowed_targets=tuple(args.allow_target)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
