"""Choose evaluation-time options on validation data, then score them once on the test set:

    python -m experiments.ablate [--out results] [--compare NAME=DIR ...]

Reads the finished grid in `results/runs/` (from `experiments.reproduce`) and writes
`results/ablation.json` and `results/ablation.md`. `--compare` adds, on validation data only, grids
retrained with a training option (each already ablated with `--out DIR`), e.g.
`python -m experiments.reproduce --out results/option_stab --models tcblran model.gamma_stab=1.0`.
"""

import experiments  # noqa: F401

import argparse
import json
import os
import sys

from tcblran_jax import checkpoint
from tcblran_studies import ablation, report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="results")
    parser.add_argument("--compare", nargs="*", default=[], metavar="NAME=DIR",
                        help="also compare retrained option grids (each ablated first) on validation")
    args = parser.parse_args(argv)
    runs = report.load_runs(os.path.join(args.out, "runs"))
    if not runs:
        print(f"error: no finished runs in {args.out}/runs; run experiments.reproduce first", file=sys.stderr)
        return 2
    table = {}
    for (system, noise, model), r in sorted(runs.items()):
        table[f"{system}/{noise}/{model}"] = ablation.ablate_run(r["run_dir"])
        t = table[f"{system}/{noise}/{model}"]
        print(f"{system}/{noise}/{model}: chosen {t['chosen']}; test median {t['test']['chosen']['median']:.3g} "
              f"(paper rollout {t['test']['paper']['median']:.3g})", flush=True)
    checkpoint.write_json_atomic(os.path.join(args.out, "ablation.json"), table)
    lines = ["| run | chosen on validation | validation median: paper -> chosen | test mean / median: paper | test mean / median: chosen |",
             "|---|---|---|---|---|"]
    fmt = lambda v: "n/a" if v is None else f"{v:.3g}"
    for key, t in table.items():
        v = t["options"]
        lines.append(f"| {key} | {t['chosen']} | {fmt(v[t['paper_option']]['validation']['median'])} -> "
                     f"{fmt(v[t['chosen']]['validation']['median'])} | {fmt(t['test']['paper']['mean'])} / "
                     f"{fmt(t['test']['paper']['median'])} | {fmt(t['test']['chosen']['mean'])} / {fmt(t['test']['chosen']['median'])} |")
    lines += ["", ablation.recommended_table(runs)]
    if args.compare:
        others = {}
        for item in args.compare:
            name, _, path = item.partition("=")
            with open(os.path.join(path, "ablation.json")) as f:
                others[name] = json.load(f)
        lines += ["", ablation.compare_training_options(table, others)]
    checkpoint.write_atomic(os.path.join(args.out, "ablation.md"), "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
