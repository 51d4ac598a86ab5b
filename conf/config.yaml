# Compose a run: python -m experiments.run system=vdp noise=20db model=blran
# The `table` group holds the paper's Table I column for each (system, noise, model).
defaults:
  - schema
  - system: pendulum
  - noise: clean
  - model: tcblran
  - model/lift: mlp  # the model's pieces (docs/extending.md)
  - model/readout: mlp
  - model/operator: free
  - train: default
  - optional table: ${system}_${noise}_${model}
  - override hydra/job_logging: delayed
  - _self_

# One folder per run, named by what it holds (noise_label: clean, 20db, 10db, ...): the run's
# files, Hydra's .hydra/ and the job log together. Set it with hydra.run.dir=DIR.
# Hydra writes nothing there before the run owns the folder, so a refused process changes nothing:
# the run writes .hydra/ itself once the folder is its own (experiments.run), and the job log is
# opened at its first line, after that (hydra/job_logging: delayed).
hydra:
  run:
    dir: outputs/${system.name}_${noise_label:${noise.snr_db}}_${model.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${system.name}_${noise_label:${noise.snr_db}}_${model.name}
  output_subdir: null
  job:
    chdir: false
  help:
    header: ${tcblran_usage:${hydra.job.name}}  # the command's console script, module and docstring
  callbacks:
    jobs:  # a multirun (-m) ends with a table of its jobs
      _target_: tcblran_studies.jobs.JobTable
  job_logging:
    loggers:
      jax._src.xla_bridge:  # "Unable to initialize backend 'tpu'" on every start
        level: WARNING
