"""Compare grids over several data seeds, on validation, and report their test scores once:

    python -m experiments.data_seeds grids=[GRID,...] [out=results/data_seeds] [allow_target=[...]]

Each GRID is a folder from `experiments.reproduce` (with `runs/`); runs are grouped by setting,
variant and `data.seed`. Writes `OUT.json` and `OUT.md`: the validation medians (what an option
is chosen on), the test errors of BLRAN, tcBLRAN, tcblran_plus and every peer, with their
spread over data seeds, and the training time. Tables mark cells with other than 3 data seeds.
"""

import experiments  # noqa: F401

import dataclasses

import hydra
from hydra.core.config_store import ConfigStore

from tcblran_jax.cli import ToolRun, one_line_config_errors, refuse_bad_input
from tcblran_jax.config import ConfigError
from tcblran_studies import data_seeds


@dataclasses.dataclass
class DataSeedsConfig:
    grids: list[str] = dataclasses.field(default_factory=list)  # grid folders, each with runs/
    out: str = "results/data_seeds"  # output path without extension
    allow_target: list[str] = dataclasses.field(default_factory=list)  # system._target_s the runs may import
    run: ToolRun = dataclasses.field(default_factory=ToolRun)  # run.debug=true: tracebacks


ConfigStore.instance().store(name="data_seeds_schema", node=DataSeedsConfig)


@one_line_config_errors
@hydra.main(config_path=experiments.TOOLS_DIR, config_name="data_seeds", version_base="1.3")
@refuse_bad_input
def main(cfg) -> None:
    runs = data_seeds.collect(list(cfg.grids))
    if not runs:
        raise ConfigError(f"grids={list(cfg.grids)}: no finished runs under them (each a folder with runs/)")
    print(data_seeds.write_report(cfg.out, list(cfg.grids), runs, allowed_targets=tuple(cfg.allow_target)))


if __name__ == "__main__":
    main()
