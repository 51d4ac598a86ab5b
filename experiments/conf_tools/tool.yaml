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
