"""Every number of `docs/results.md`, in one command:

    python -m experiments.beyond [dry_run=true]

Runs, in order, the grids and reports below (each `experiments.reproduce` reuses finished runs,
so a rerun only re-evaluates them): the paper's grid, the evaluation-time ablation on validation
data, the retrained option grids and their comparison, the recommended `tcblran_plus`, the grids
for data seeds 1 and 2 with their ablations, the 4x-steps option for data seeds 1 and 2 (and for
VdP, whose paper length is 2400 steps, data seeds 0-2), the consistency term switched on at epoch
50 and the several-trajectory options for data seeds 0-2, and the report over data seeds
(`results/data_seeds.md`). Each option grid names its variant, `+experiment=NAME`
(`conf/experiment/NAME.yaml`), so its runs record which variant they are.
"""

import experiments

import dataclasses
import shlex
import subprocess
import sys

import hydra
from hydra.core.config_store import ConfigStore

from tcblran_jax.cli import ToolRun, one_line_config_errors
from tcblran_studies.grid import MODELS

DATA_SEEDS = (0, 1, 2)
REPRODUCE, ABLATE = "experiments.reproduce", "experiments.ablate"
PENDULUM_DUFFING, VDP = ("system=pendulum,duffing",), ("system=vdp",)
# The named variants (conf/experiment/NAME.yaml) over data seeds: (name, systems, model, data seeds),
# each grid in results/option_NAME/seedS.
VARIANTS = (
    ("steps2400", PENDULUM_DUFFING, "tcblran", DATA_SEEDS[1:]),  # 4x the paper's steps where an epoch is one step
    ("steps9600", VDP, "tcblran", DATA_SEEDS),  # ... and on VdP, whose epoch is four steps
    ("tc50", (), "tcblran", DATA_SEEDS),  # the consistency term from epoch 50, as in the authors' earlier code
    ("traj4", PENDULUM_DUFFING, "tcblran_plus", DATA_SEEDS),
    ("traj2", VDP, "tcblran_plus", DATA_SEEDS),
)


def option_grid(name: str, out: str, *options: str, models: str = "tcblran") -> list[str]:
    """`experiments.reproduce` of the variant `name` into `out`."""
    return [*reproduce(out, models), *options, f"+experiment={name}"]


def reproduce(out: str, models: str) -> list[str]:
    """`experiments.reproduce` of `models` (a comma list) into the grid folder `out`."""
    return [REPRODUCE, f"hydra.sweep.dir={out}/runs", f"model={models}"]


def paper_steps() -> list[list[str]]:
    """The paper's grid, its ablation, the seed-0 option grids compared on validation, tcblran_plus."""
    return [
        [REPRODUCE],
        [ABLATE],
        option_grid("stab", "results/option_stab"),
        [ABLATE, "out=results/option_stab"],
        option_grid("steps2400", "results/option_steps2400", *PENDULUM_DUFFING),
        [ABLATE, "out=results/option_steps2400"],
        [ABLATE, "compare={steps2400:results/option_steps2400,stab:results/option_stab}"],
        reproduce("results/tcblran_plus", "tcblran_plus"),
    ]


def commands() -> list[list[str]]:
    """The argument lists of every step, in order."""
    steps = paper_steps()
    grids = ["results", "results/tcblran_plus", "results/option_steps2400"]
    for s in DATA_SEEDS[1:]:
        out = f"results/data_seed{s}"
        steps += [[*reproduce(out, ",".join(MODELS)), f"data.seed={s}"], [ABLATE, f"out={out}"]]
        grids.append(out)
    for name, systems, model, seeds in VARIANTS:
        for s in seeds:
            out = f"results/option_{name}/seed{s}"
            steps.append([*option_grid(name, out, *systems, models=model), f"data.seed={s}"])
            grids.append(out)
    steps.append(["experiments.data_seeds", "out=results/data_seeds", f"grids=[{','.join(grids)}]"])
    return steps


@dataclasses.dataclass
class BeyondConfig:
    dry_run: bool = False  # print the commands only
    run: ToolRun = dataclasses.field(default_factory=ToolRun)  # run.debug=true: tracebacks


ConfigStore.instance().store(name="beyond_schema", node=BeyondConfig)


@one_line_config_errors
@hydra.main(config_path=experiments.TOOLS_DIR, config_name="beyond", version_base="1.3")
def main(cfg) -> None:
    for step in commands():
        print("+ python -m " + shlex.join(step), flush=True)
        if not cfg.dry_run and subprocess.call([sys.executable, "-m", *step]) != 0:
            print(f"error: step failed: python -m {shlex.join(step)}", file=sys.stderr)
            sys.exit(1)


if __name__ == "__main__":
    main()
