"""Benchmark training and the paper grid: `python -m experiments.benchmark [--quick] [--json PATH]`.

Step times (vmapped seeds vs a loop of single-seed programs), compile, data simulation, the real
training loop, the projected (and with `--measure-grid` the measured) paper grid, memory, the
default run's start-up, and (with `--torch-python`) the same step in PyTorch. Compile times are
cold: the persistent compilation cache is off for this process and the subprocesses it starts,
except the start-up probe, which measures a warm start on purpose.
This file is intentionally kept short: all logic lives in `tcblran_bench.benchmark`.
"""

import os

os.environ["JAX_COMPILATION_CACHE_DIR"] = ""  # before `experiments` turns the cache on

import experiments  # noqa: E402,F401  (host devices, before JAX starts)

import sys  # noqa: E402

from tcblran_bench import benchmark  # noqa: E402

if __name__ == "__main__":
    sys.exit(benchmark.main())
