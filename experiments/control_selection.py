"""Choose the learned controller by the rule of `tcblran_studies.control_selection`, written before
its runs, from a control grid trained and studied on validation data:

    python -m experiments.control_grid out=SEL models=[tcblran] \\
        'variants=[classical_ft,classical_b,classical_xcorr,classical_lstsq,tcblran_h20]' \\
        'train_overrides=[data.seed=2,data.split=validation,train.seeds=3]' \\
        control.split=validation control.num_ics=10 control.seeds=3
    python -m experiments.control_selection out=SEL

Writes `SEL/selection.json` and `SEL/selection.md` (docs/control_learning.md).
"""

import experiments  # noqa: F401  (host devices, before JAX starts)

import dataclasses
import os

import hydra
from hydra.core.config_store import ConfigStore

from tcblran_jax.cli import ToolRun, invocation, one_line_config_errors, refuse_bad_input
from tcblran_jax.config import ConfigError
from tcblran_studies import control_selection


@dataclasses.dataclass
class ControlSelectionConfig:
    out: str = "results/control_selection"  # a control grid's folder (with control_summary.json)
    run: ToolRun = dataclasses.field(default_factory=ToolRun)  # run.debug=true: tracebacks


ConfigStore.instance().store(name="control_selection_schema", node=ControlSelectionConfig)


@one_line_config_errors
@hydra.main(config_path=experiments.TOOLS_DIR, config_name="control_selection", version_base="1.3")
@refuse_bad_input
def main(cfg) -> None:
    if not os.path.isfile(os.path.join(cfg.out, "control_summary.json")):
        raise ConfigError(f"out={cfg.out}: no control_summary.json; run experiments.control_grid out={cfg.out} first")
    print(control_selection.write(cfg.out, invocation("experiments.control_selection"))[1])


if __name__ == "__main__":
    main()
