"""Every number of the README's "Beyond the paper" section, in one command:

    python -m experiments.beyond [--dry-run]

Runs, in order, the grids and reports below (each `experiments.reproduce` reuses finished runs,
so a rerun only re-evaluates them): the paper's grid, the evaluation-time ablation on validation
data, the retrained option grids and their comparison, the recommended `tcblran_plus`, the grids
for data seeds 1 and 2 with their ablations, the 4x-steps option for data seeds 1 and 2 (and for
VdP, whose paper length is 2400 steps, data seeds 0-2), the consistency term switched on at epoch
50 and the several-trajectory options for data seeds 0-2, and the report over data seeds
(`results/data_seeds.md`).
"""

import argparse
import shlex
import subprocess
import sys

DATA_SEEDS = (0, 1, 2)
PLUS = "--models", "tcblran_plus"


def commands() -> list[list[str]]:
    """The argument lists of every step, in order."""
    reproduce, ablate = ["experiments.reproduce"], ["experiments.ablate"]
    steps = [
        reproduce,
        ablate,
        [*reproduce, "--out", "results/option_stab", "--models", "tcblran", "model.gamma_stab=1.0"],
        [*ablate, "--out", "results/option_stab"],
        [*reproduce, "--out", "results/option_steps2400", "--systems", "pendulum,duffing", "--models", "tcblran",
         "train.steps=2400"],
        [*ablate, "--out", "results/option_steps2400"],
        [*ablate, "--compare", "steps2400=results/option_steps2400", "stab=results/option_stab"],
        [*reproduce, "--out", "results/tcblran_plus", *PLUS],
    ]
    grids = ["results", "results/tcblran_plus", "results/option_steps2400"]
    for s in DATA_SEEDS[1:]:
        steps.append([*reproduce, "--out", f"results/data_seed{s}", "--models", "blran,tcblran,tcblran_plus",
                      f"data.seed={s}"])
        steps.append([*ablate, "--out", f"results/data_seed{s}"])
        grids.append(f"results/data_seed{s}")
    for s in DATA_SEEDS[1:]:  # 4x the paper's steps where an epoch is one step (a VdP epoch is four)
        out = f"results/option_steps2400/seed{s}"
        steps.append([*reproduce, "--out", out, "--systems", "pendulum,duffing", "--models", "tcblran",
                      "train.steps=2400", f"data.seed={s}"])
        grids.append(out)
    for s in DATA_SEEDS:
        out = f"results/option_steps9600/seed{s}"
        steps.append([*reproduce, "--out", out, "--systems", "vdp", "--models", "tcblran", "train.steps=9600",
                      f"data.seed={s}"])
        grids.append(out)
    for s in DATA_SEEDS:  # the consistency term from epoch 50, as in the authors' earlier code
        out = f"results/option_tc50/seed{s}"
        steps.append([*reproduce, "--out", out, "--models", "tcblran", "model.tc_start_epoch=50", f"data.seed={s}"])
        grids.append(out)
    for n, systems in ((4, "pendulum,duffing"), (2, "vdp")):
        for s in DATA_SEEDS:
            out = f"results/option_traj{n}/seed{s}"
            steps.append([*reproduce, "--out", out, "--systems", systems, *PLUS, f"data.train_trajectories={n}",
                          f"data.seed={s}"])
            grids.append(out)
    steps.append(["experiments.data_seeds", "--out", "results/data_seeds", *grids])
    return steps


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dry-run", action="store_true", help="print the commands only")
    args = parser.parse_args(argv)
    for step in commands():
        print("+ python -m " + " ".join(shlex.quote(a) for a in step), flush=True)
        if not args.dry_run and subprocess.call([sys.executable, "-m", *step]) != 0:
            print(f"error: step failed: python -m {' '.join(step)}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
