"""The benchmark's instruments: CPU accounting, peak memory and the machine."""

import jax
import numpy as np

from tcblran_bench import instruments


def test_cpu_meter_counts_this_process_busy_time():
    with instruments.cpu_meter() as cpu:
        x = 0.0
        for i in range(2_000_000):
            x += i * 0.5
    assert cpu["wall_s"] > 0 and 0 < cpu["own_cpu_s"] <= 2 * cpu["wall_s"] + 0.05
    assert cpu["other_cpu_s"] is None or cpu["other_cpu_s"] >= 0


def test_peak_memory_grows_with_an_allocation_and_the_machine_is_described():
    before = instruments.rss_mb()
    block = np.ones(64 * 2**20 // 8)  # 64 MiB, touched
    assert instruments.rss_mb() >= before and instruments.status_mb("VmRSS") > 64
    del block
    info = instruments.machine_info()
    assert info["backend"] == jax.default_backend() and info["cores"] >= 1 and info["jax"] == jax.__version__
