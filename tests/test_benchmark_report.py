"""The benchmark's tables and targets, from a measured results file (no timing here)."""

import json
import os

from tcblran_bench import benchmark
from tcblran_bench.report import format_report, md_table

RESULTS = os.path.join(os.path.dirname(__file__), os.pardir, "results", "benchmark_cpu.json")


def test_md_table_formats_cells():
    assert md_table(["a", "b"], [[1.234, None], [True, "x"]]) == "| a | b |\n|---|---|\n| 1.23 | - |\n| yes | x |"


def test_report_and_targets_come_from_the_measurements():
    with open(RESULTS) as f:
        results = json.load(f)
    text = format_report(results)
    row = next(r for r in results["steps"]["pendulum"]["rows"] if r["seeds"] == 10)
    assert f"| 10 | vmap | 2 | {row['vmapped']['median_ms']:.2f} |" in text
    assert f"measured `experiments.reproduce`: {results['grid_measured']['wall_s']:.1f} s" in text
    targets = {t["target"]: t for t in benchmark.check_targets(results)}
    assert targets["grid_s"]["value"] == results["grid_measured"]["wall_s"]
    assert targets["grid_s"]["met"] is (results["grid_measured"]["wall_s"] <= 480)
    assert targets["real_loop_ms_per_step"]["value"] == results["real"]["pendulum"]["full_all_in_ms_per_step"]
