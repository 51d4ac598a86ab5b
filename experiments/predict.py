"""Open-loop predictions of a finished run:

    python -m experiments.predict run_dir=DIR input=IN.npz output=OUT.npz

`IN.npz` holds raw initial observations `y0 (N, n)` and inputs `u (N, K, m)`; `OUT.npz` gets
`y (S, N, K+1, n)` for the S seeds, `y_mean` and `y_median (N, K+1, n)` over the seeds that did
not diverge, `seeds_in_mean` and `warnings`, in the same raw units as the input. `OUT.npz` may lie
in no run folder, and an existing one is replaced only with `overwrite=true`.
"""

import experiments  # noqa: F401  (host devices, before JAX starts)

import dataclasses
import logging

import hydra
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, OmegaConf

from tcblran_jax import inference
from tcblran_jax.cli import ToolRun, one_line_config_errors, refuse_bad_input
from tcblran_jax.config import ConfigError


@dataclasses.dataclass
class PredictConfig:
    run_dir: str = MISSING  # a finished run's folder
    input: str = MISSING  # IN.npz
    output: str = MISSING  # OUT.npz (not the input, not in a run folder)
    overwrite: bool = False  # replace an existing OUT.npz
    run: ToolRun = dataclasses.field(default_factory=ToolRun)  # run.debug=true: tracebacks


ConfigStore.instance().store(name="predict_schema", node=PredictConfig)


def arguments(cfg) -> dict:
    """The three paths and `overwrite`; a missing path is a `ConfigError` naming it."""
    missing = [k for k in ("run_dir", "input", "output") if OmegaConf.is_missing(cfg, k)]
    if missing:
        raise ConfigError(f"missing argument(s) {[k + '=...' for k in missing]}")
    return {k: cfg[k] for k in ("run_dir", "input", "output", "overwrite")}


@one_line_config_errors
@hydra.main(config_path=experiments.TOOLS_DIR, config_name="predict", version_base="1.3")
@refuse_bad_input
def main(cfg) -> None:
    args = arguments(cfg)
    inference.run(args)
    logging.getLogger("tcblran_jax").info("wrote %s", args["output"])


if __name__ == "__main__":
    main()
