"""Train and evaluate one configuration: `python -m experiments.run system=vdp noise=20db`.

This file is intentionally kept short: all logic lives in `tcblran_jax.run`.
"""

import experiments  # noqa: F401  (host devices, before JAX starts)

import os

import hydra
from hydra.core.hydra_config import HydraConfig

from tcblran_jax import config as config_lib
from tcblran_jax import run as run_lib
from tcblran_jax.cli import refuse_bad_input
from tcblran_studies import plots

config_lib.register()


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
@refuse_bad_input
def main(cfg) -> None:
    typed = config_lib.validate(config_lib.to_config(cfg))
    out_dir = typed.run.out_dir or HydraConfig.get().runtime.output_dir
    results = run_lib.train_and_evaluate(typed, out_dir)
    if "evaluation" in results:
        plots.run_error_vs_time(results, os.path.join(out_dir, "error_vs_time"))


if __name__ == "__main__":
    main()
