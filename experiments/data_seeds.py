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

from tcblran_jax import checkpoint
from tcblran_studies import data_seeds


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="results/data_seeds", help="output path without extension")
    parser.add_argument("grids", nargs="+", help="grid folders, each with runs/")
    args = parser.parse_args(argv)
    runs = data_seeds.collect(args.grids)
    if not runs:
        print(f"error: no finished runs under {args.grids}", file=sys.stderr)
        return 2
    table = data_seeds.summarize(runs)
    checkpoint.write_json_atomic(args.out + ".json", {"grids": args.grids, "table": table})
    text = "\n".join([
        "Validation medians (per seed / seed-median ensemble), mean [min, max] over data seeds:", "",
        data_seeds.validation_table(table), "",
        "Test errors, mean [min, max] over data seeds / mean of the medians (± std of the model-seed means):", "",
        data_seeds.test_table(table), "", "Test errors of the classical peers, mean [min, max] over data seeds:", "",
        data_seeds.peers_table(table), "", data_seeds.train_time_line(table), ""])
    checkpoint.write_atomic(args.out + ".md", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
