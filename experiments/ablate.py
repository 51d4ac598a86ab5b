"""Choose evaluation-time options on validation data, then score them once on the test set:

    python -m experiments.ablate [out=results] [compare={NAME:DIR,...}] [allow_target=[MODULE.FACTORY]]

Reads the finished grid in `OUT/runs/` (from `experiments.reproduce`) and writes `OUT/ablation.json`
and `OUT/ablation.md`. `compare` adds, on validation data only, grids retrained with a training
option (each already ablated with `out=DIR`), e.g. one from
`python -m experiments.reproduce hydra.sweep.dir=results/option_stab/runs model=tcblran +experiment=stab`.
"""

import experiments  # noqa: F401

import dataclasses
import os

import hydra
from hydra.core.config_store import ConfigStore

from tcblran_jax.cli import ToolRun, one_line_config_errors, refuse_bad_input
from tcblran_jax.config import ConfigError
from tcblran_studies import ablation, report


@dataclasses.dataclass
class AblateConfig:
    out: str = "results"  # a grid folder of experiments.reproduce (with runs/)
    compare: dict[str, str] = dataclasses.field(default_factory=dict)  # NAME: DIR of option grids, on validation
    allow_target: list[str] = dataclasses.field(default_factory=list)  # system._target_s the runs may import
    run: ToolRun = dataclasses.field(default_factory=ToolRun)  # run.debug=true: tracebacks


ConfigStore.instance().store(name="ablate_schema", node=AblateConfig)


@one_line_config_errors
@hydra.main(config_path=experiments.TOOLS_DIR, config_name="ablate", version_base="1.3")
@refuse_bad_input
def main(cfg) -> None:
    runs = report.load_runs(os.path.join(cfg.out, "runs"))
    if not runs:
        raise ConfigError(f"out={cfg.out}: no finished runs in {cfg.out}/runs; run experiments.reproduce first")
    print(ablation.write_report(cfg.out, runs, dict(cfg.compare), allowed_targets=tuple(cfg.allow_target)))


if __name__ == "__main__":
    main()
