"""The benchmark's profile: interval arithmetic against brute force, a synthetic trace, a real one."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tcblran_bench import loop_profile as profile


def test_union_and_clipping_match_a_mask():
    rng = np.random.default_rng(0)
    for _ in range(50):
        starts = rng.integers(0, 200, size=8)
        intervals = [(int(a), int(a + rng.integers(1, 40))) for a in starts]
        windows = [(30, 90), (120, 170)]
        mask = np.zeros(300, bool)
        for a, b in intervals:
            mask[a:b] = True
        assert profile.union_ns(intervals) == mask.sum()
        inside = np.zeros(300, bool)
        for lo, hi in windows:
            inside[lo:hi] = True
        assert profile.union_ns(profile.clipped(intervals, windows)) == (mask & inside).sum()


def test_nesting():
    line = [(0, 100, "while.1"), (10, 20, "dot.2"), (30, 60, "fusion.3"), (40, 50, "copy.4"), (120, 130, "dot.5")]
    assert profile.outermost(line) == [(0, 100, "while.1"), (120, 130, "dot.5")]
    assert profile.leaves(line) == [(10, 20, "dot.2"), (40, 50, "copy.4"), (120, 130, "dot.5")]
    assert profile.kernel_kind("ynn_fusion.12") == "ynn_fusion" and profile.kernel_kind("dot") == "dot"


def test_summary_of_a_synthetic_trace():
    lines = {
        "python#0": [(0, 1000, "phase:train"), (1000, 1100, "phase:metrics"), (2000, 3000, "phase:train")],
        f"{profile.DEVICE_LINE}/1#1": [(0, 900, "ThunkExecutor::Execute"), (10, 410, "dot.1"), (500, 600, "fusion.2"),
                                       (2000, 3000, "ThunkExecutor::Execute"), (2000, 2600, "dot.3")],
        f"{profile.DEVICE_LINE}/2#2": [(100, 600, "ThunkExecutor::Execute"), (2500, 3000, "ThunkExecutor::Execute")],
        "checkpoint#3": [(800, 1300, profile.WRITER)],
    }
    s = profile.summarize(lines, steps=4)
    assert s["train_s"] == pytest.approx(2e-6)
    assert s["phases_s"]["metrics"] == pytest.approx(1e-7)
    assert s["device_busy_fraction"] == pytest.approx([0.95, 0.5])
    assert s["writer_s"] == pytest.approx(5e-7) and s["writer_during_train_s"] == pytest.approx(2e-7)
    assert s["kernels_per_step"] == 0.75 and s["kernel_s"] == pytest.approx(1.1e-6)
    assert s["kernel_share"] == pytest.approx({"dot": 10 / 11, "fusion": 1 / 11})


def test_a_real_trace_is_read_and_summarized(tmp_path):
    step = jax.jit(lambda x: jax.lax.fori_loop(0, 20, lambda i, y: jnp.tanh(y @ y), x))
    x = jnp.eye(64) * 0.5
    step(x).block_until_ready()
    options = jax.profiler.ProfileOptions()
    options.python_tracer_level = 0
    jax.profiler.start_trace(str(tmp_path), profiler_options=options)
    try:
        for _ in range(3):
            with jax.profiler.TraceAnnotation("phase:train"):
                x = step(x).block_until_ready()
    finally:
        jax.profiler.stop_trace()
    s = profile.summarize(profile.read_trace(str(tmp_path)), steps=3)
    assert s["train_s"] > 0 and s["kernel_s"] > 0
    assert s["kernels_per_step"] >= 20  # at least the loop's 20 products per call
    assert all(0 < f <= 1 for f in s["device_busy_fraction"]) and s["device_busy_fraction"]
