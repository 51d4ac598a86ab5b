"""The benchmark's tables and targets, from a measured results file (no timing here)."""

import json
import os
import sys

import pytest

from tcblran_bench import benchmark
from tcblran_bench.report import format_report, md_table
from tcblran_bench.settings import QUICK, Plan
from tcblran_bench.targets import check_targets
from tcblran_jax.config import ConfigError

RESULTS = os.path.join(os.path.dirname(__file__), os.pardir, "results", "benchmark_cpu.json")


def test_md_table_formats_cells():
    assert md_table(["a", "b"], [[1.234, None], [True, "x"]]) == "| a | b |\n|---|---|\n| 1.23 | - |\n| yes | x |"


def test_report_and_targets_come_from_the_measurements():
    with open(RESULTS) as f:
        results = json.load(f)
    text = format_report(results)
    row = next(r for r in results["steps"]["pendulum"]["rows"] if r["seeds"] == 10)
    assert f"| 10 | {row['batching']} | 2 | {row['vmapped']['median_ms']:.2f} |" in text
    assert f"| cold | {results['startup']['cold']['wall_s']:.2f} |" in text
    assert f"10 seed(s) {results['torch']['ms_per_step']['10']:.2f} ms/step" in text
    targets = {t["target"]: t for t in check_targets(results)}
    assert targets["startup_warm_s"]["value"] == results["startup"]["warm"]["wall_s"]
    assert targets["startup_warm_s"]["met"] is (results["startup"]["warm"]["wall_s"] <= 7)
    real = results["real"]["pendulum"]
    assert targets["real_vs_torch"]["value"] == real["loop_ms_per_step"] / results["torch"]["ms_per_step"]["10"]
    assert targets["real_vs_chunk_pendulum"]["value"] == real["loop_ms_per_step"] / row["vmapped"]["median_ms"]
    assert targets["grid_s"]["value"] == results["grid"]["total_s"]
    cold = results["startup"]["cold"]
    assert targets["cold_outside_train"]["value"] == pytest.approx(cold["wall_s"] / cold["timing"]["train_s"] - 1)


def test_the_benchmark_compiles_without_the_persistent_cache():
    """Its compile times are cold: `python -m experiments.benchmark` turns the cache off in its own
    process and in what it starts."""
    import subprocess

    code = ("import os, runpy; runpy.run_module('experiments.benchmark')  # as `python -m`, without its main\n"
            "import jax; print(jax.config.jax_enable_compilation_cache, repr(os.environ['JAX_COMPILATION_CACHE_DIR']))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "''"]


def test_missing_parts_are_not_measured():
    targets = check_targets({"real": {}, "steps": {}})
    assert all(t["value"] is None and t["met"] is None and t["note"] == "not measured" for t in targets)


def _command_line(**given):
    """The benchmark's typed command line, as Hydra builds it from the schema."""
    from omegaconf import OmegaConf

    return OmegaConf.merge(OmegaConf.structured(benchmark.BenchmarkConfig), given)


@pytest.mark.parametrize("given, message", [
    ({"settings": ["pendulum", "foo"]}, "settings=['pendulum', 'foo']: expected one or more of"),
    ({"settings": []}, "settings=[]"),
    ({"batching": ["vmap", "scan"]}, "batching=['vmap', 'scan']"),
    ({"skip": ["grid", "gpu"]}, "skip=['grid', 'gpu']"),
    ({"seeds": [10, 0]}, "seeds=[10, 0]: positive seed counts"),
    ({"min_steps": 0}, "min_steps=0 must be >= 1"),
])
def test_the_command_line_refuses_bad_choices_in_one_line(given, message):
    with pytest.raises(ConfigError) as err:
        benchmark.check(_command_line(**given))
    assert message in str(err.value) and "\n" not in str(err.value)


def test_the_plan_takes_what_the_command_line_gives_over_the_quick_defaults():
    plan = benchmark.make_plan(_command_line(quick=True, seeds=[3], min_calls=7))
    assert plan.seeds == (3,) and plan.min_calls == 7
    assert plan.chunk_epochs == QUICK.chunk_epochs and plan.min_steps == QUICK.min_steps
    assert benchmark.make_plan(_command_line()) == Plan()


def test_a_failing_pytorch_script_is_one_line(tmp_path):
    from tcblran_bench.pytorch import torch_reference

    script = tmp_path / "step.py"
    script.write_text("import sys, json\nif sys.argv[1] == 'ok':\n    print(json.dumps({'ms': 1.5}))\n"
                      "else:\n    raise SystemExit('no torch here')\n")
    assert torch_reference(sys.executable, str(script), "ok") == {"ms": 1.5}
    with pytest.raises(ConfigError, match=r"step.py failed in .*: no torch here$"):
        torch_reference(sys.executable, str(script), "bad")


def test_a_module_beside_the_pytorch_script_shadows_nothing(tmp_path):
    # torch_step.py runs as a script from tcblran_bench/; a 'profile.py' there once broke torch's import of cProfile
    from tcblran_bench.pytorch import torch_reference

    (tmp_path / "profile.py").write_text("raise ImportError('the shadowing module was imported')\n")
    script = tmp_path / "step.py"
    script.write_text("import cProfile, json\nprint(json.dumps({'ok': True}))\n")
    assert torch_reference(sys.executable, str(script)) == {"ok": True}


def test_the_scale_table_fits_peak_memory_per_sample():
    from tcblran_bench.report import scale_table
    from tcblran_bench.scale import per_sample_bytes

    row = lambda n, seeds=1, parts=0: {"samples": n, "seeds": seeds, "parts": parts, "budget_mb": 32.0, "channels": 65,  # noqa: E731
                                       "data_mb": 1.0, "series_mb": 0.5, "peak_rss_mb": 300 + 600 * n / 2**20,
                                       "ms_per_step": 2.0, "steps_timed": 256}
    rows = [row(10**4), row(10**6), row(10**5, seeds=10), row(10**6, parts=9),
            {"samples": 10**8, "seeds": 1, "budget_mb": None, "error": "MemoryError"}]
    fit = per_sample_bytes(rows)  # the one-seed resident rows: on the line 300 MB + 600 bytes x samples
    assert fit["bytes_per_sample"] == pytest.approx(600) and fit["base_mb"] == pytest.approx(300)
    text = scale_table({"rows": rows, **fit})
    assert "streamed, 9 parts of 16 MB" in text and "| 100000000 | 1 | MemoryError |" in text
