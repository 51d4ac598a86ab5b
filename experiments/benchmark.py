"""Benchmark training and the paper grid: `python -m experiments.benchmark [quick=true] [json=PATH]`.

Step times (vmapped seeds vs a loop of single-seed programs), compile, data simulation, the real
training loop, the projected (and with `measure_grid=true` the measured) paper grid, memory, the
default run's start-up, and (with `torch_python=PYTHON`) the same step in PyTorch. Compile times
are cold: the persistent compilation cache is off for this process and the subprocesses it
starts, except the start-up probe, which measures a warm start on purpose. Every argument is a
field of `tcblran_bench.benchmark.BenchmarkConfig`; `'overrides=["train.seeds=4"]'` applies
Hydra overrides to every setting. All logic lives in `tcblran_bench` (its `benchmark` module runs the parts).
"""

import os

os.environ["JAX_COMPILATION_CACHE_DIR"] = ""  # the subprocesses' cache off (they inherit it)

import experiments  # noqa: E402,F401  (host devices, before JAX starts)

import hydra  # noqa: E402
import jax  # noqa: E402
from hydra.core.config_store import ConfigStore  # noqa: E402

from tcblran_bench import benchmark  # noqa: E402
from tcblran_jax.cli import one_line_config_errors, refuse_bad_input  # noqa: E402

ConfigStore.instance().store(name="benchmark_schema", node=benchmark.BenchmarkConfig)
# `python -m` imports the `experiments` package first, and JAX read the cache's folder from the
# environment then: this process's cache goes off here, before its first compile.
jax.config.update("jax_enable_compilation_cache", False)


@one_line_config_errors
@hydra.main(config_path=experiments.TOOLS_DIR, config_name="benchmark", version_base="1.3")
@refuse_bad_input
def main(cfg) -> None:
    benchmark.write(benchmark.run(cfg), cfg.json)


if __name__ == "__main__":
    main()
