"""The benchmark's instruments: call spans, compile events, CPU accounting and peak memory."""

import types

import jax
import jax.numpy as jnp
import numpy as np

from tcblran_bench import instruments


def test_spy_records_every_call_and_restores_the_function():
    module = types.SimpleNamespace(double=lambda x: 2 * x)
    original = module.double
    with instruments.spy(module, "double") as spans:
        assert module.double(3) == 6 and module.double(4) == 8
    assert module.double is original
    assert len(spans) == 2 and all(end >= start for start, end in spans) and spans[0][1] <= spans[1][0]


def test_compile_clock_sees_a_new_compile_and_not_a_cached_call():
    f = jax.jit(lambda x: jnp.sin(x) * 3.0 + x.shape[0])
    with instruments.compile_clock() as first:
        f(np.arange(7.0)).block_until_ready()
    with instruments.compile_clock() as again:
        f(np.arange(7.0)).block_until_ready()
    assert first and all(seconds >= 0 for _, seconds in first)
    assert not again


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
