"""Train and evaluate one configuration: `python -m experiments.run system=vdp noise=20db`.

This file is intentionally kept short: all logic lives in `tcblran_jax.experiment`.
"""

import experiments  # noqa: F401  (host devices, before JAX starts)

import hydra
from hydra.core.hydra_config import HydraConfig

from tcblran_jax import config as config_lib
from tcblran_jax import experiment
from tcblran_jax.cli import refuse_bad_input

config_lib.register()


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
@refuse_bad_input
def main(cfg) -> None:
    typed = config_lib.validate(config_lib.to_config(cfg))
    out_dir = typed.out_dir or HydraConfig.get().runtime.output_dir
    experiment.train_and_evaluate(typed, out_dir)


if __name__ == "__main__":
    main()
