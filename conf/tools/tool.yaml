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
    header: ${tcblran_usage:${hydra.job.name}}  # the command's console script, module and docstring
    # the commands here use no config group (but control, whose header names its own): none listed
    template: "${hydra.help.header}\n== Config ==\nOverride anything in the config (foo.bar=value)\n\n$CONFIG\n${hydra.help.footer}"
