# Compose a run: python -m experiments.run system=vdp noise=20db model=blran
# The `table` group holds the paper's Table I column for each (system, noise, model).
defaults:
  - schema
  - system: pendulum
  - noise: clean
  - model: tcblran
  - train: default
  - optional table: ${system}_${noise}_${model}
  - _self_

hydra:
  run:
    dir: outputs/${system.name}_${noise.name}_${model.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${system.name}_${noise.name}_${model.name}
  job:
    chdir: false
