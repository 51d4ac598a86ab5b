"""How many Gauss-Newton iterations per control step the closed loop needs, measured on the runs'
validation trajectories (never the test ones): each run, task and iteration count is one control
study (`tcblran_studies.control.study` with `split=validation`), and the table compares every
controller's median error relative to no control across the counts.
"""

from __future__ import annotations

import os

import jax

from tcblran_jax import atomic
from tcblran_jax.choices import Split
from tcblran_jax.control import MPC, Task
from tcblran_jax.loading import read_results
from tcblran_studies import control as study_lib
from tcblran_studies.tables import markdown_table

TASKS = (Task.track, Task.regulate)


def measure(run_dirs, iterations, *, num_ics: int, seeds: int, steps: int | None = None, log=print) -> list[dict]:
    """One row per (run, task, iteration count, controller): its median error relative to none."""
    rows = []
    for run_dir in run_dirs:
        u_max = float(read_results(run_dir)["config"]["system"]["u_max"])
        for task in TASKS:
            for count in iterations:
                setting = study_lib.Setting(task, MPC(iterations=count, u_max=u_max), num_ics=num_ics, seeds=seeds,
                                            steps=steps, split=Split.validation)
                results, _, _ = study_lib.study(run_dir, setting)
                log(f"{run_dir} {task} iterations={count}: {results['wall_s']:.0f} s")
                rows += [{"run": _name(run_dir), "task": str(task), "iterations": count, "controller": name,
                          "relative_to_none": m["relative_to_none"]["median"],
                          "loop_wall_s": m.get("loop_wall_s")}
                         for name, m in results["methods"].items() if name != "none"]
        # every count is a new static MPC, so its closed loops compile anew: drop the executables of
        # a finished run, whose LLVM code mappings otherwise exhaust vm.max_map_count (it did)
        jax.clear_caches()
    return rows


def _name(run_dir: str) -> str:
    """`REGIME/RUN` for a grid's `REGIME/runs/RUN`, else the folder's name."""
    parts = os.path.normpath(run_dir).split(os.sep)
    return f"{parts[-3]}/{parts[-1]}" if len(parts) >= 3 and parts[-2] == "runs" else parts[-1]


def table(rows: list[dict]) -> str:
    """Controllers by row, iteration counts by column; the last column is the largest ratio of a
    count's error to the most iterations' (taken as converged)."""
    counts = sorted({r["iterations"] for r in rows})
    cells = {}
    for r in rows:
        cells.setdefault((r["run"], r["task"], r["controller"]), {})[r["iterations"]] = r["relative_to_none"]
    lines = []
    for (run, task, controller), by_count in cells.items():
        most = by_count[counts[-1]]
        worst = max(by_count[c] / most for c in counts[:-1]) if most else float("nan")
        lines.append([run, task, controller, *(by_count.get(c) for c in counts), worst])
    return markdown_table(["run", "task", "controller", *(f"{c} it." for c in counts),
                           f"max ratio to {counts[-1]} it."], lines, digits=4)


def write(out: str, rows: list[dict], command: str) -> str:
    """`OUT.json` and `OUT.md`; returns the Markdown."""
    text = (f"# Gauss-Newton iterations per control step, on validation trajectories\n\n`{command}`\n\n"
            "Median over initial states (and seeds) of the closed-loop error relative to no control.\n\n"
            + table(rows) + "\n")
    atomic.write_json_atomic(out + ".json", {"command": command, "rows": rows})
    atomic.write_atomic(out + ".md", text)
    return text
