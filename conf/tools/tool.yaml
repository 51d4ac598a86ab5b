# @package _global_
# What every tool here shares: it runs in the current folder, writes no .hydra/ of its own, logs to
# stdout, and silences JAX's "Unable to initialize backend 'tpu'" line.
hydra:
  run:
    dir: .
  output_subdir: null
  job_logging:
    loggers:
      jax._src.xla_bridge:
        level: WARNING
  help:
    header: |
      python -m experiments.${hydra.job.name} [key=value ...]
      Every key is in the config below, with its default. What the command does and what each key
      means: python -c "import experiments.${hydra.job.name} as m; print(m.__doc__)"
