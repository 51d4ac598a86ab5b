"""Benchmark training and the paper grid: `python -m experiments.benchmark [--quick] [--json PATH]`.

Step times (vmapped seeds vs a loop of single-seed programs), compile, data simulation, the real
training loop, the projected (and with `--measure-grid` the measured) paper grid, and memory.
This file is intentionally kept short: all logic lives in `tcblran_jax.benchmark`.
"""

import experiments  # noqa: F401  (host devices, before JAX starts)

import sys

from tcblran_jax import benchmark

if __name__ == "__main__":
    sys.exit(benchmark.main())
