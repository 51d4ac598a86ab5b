"""Reproduce the paper's grid: `python -m experiments.reproduce [OVERRIDES...]`.

One Hydra multirun of `experiments.run` (`conf/reproduce.yaml`) over 3 systems x {clean, 20 dB}
x {BLRAN, tcBLRAN}; every run resumes from its checkpoints or is reused. When the sweep ends, a
callback writes `summary.json`, `summary.md` and the figures beside `runs/`. Overrides are the
run's, e.g. `hydra.sweep.dir=OUT/runs` (default `results/runs`), `system=pendulum`,
`model=tcblran_plus`, `+experiment=NAME` (`conf/experiment/NAME.yaml`), `data.seed=1`,
`hydra/launcher=parallel`, or `+debug=small train.epochs=5` for a quick look.
"""

import experiments  # noqa: F401  (host devices, before JAX starts)

import hydra

from experiments.run import task
from tcblran_jax.cli import one_line_config_errors

main = one_line_config_errors(hydra.main(config_path=experiments.CONF_DIR, config_name="reproduce", version_base="1.3")(task))

if __name__ == "__main__":
    main()
