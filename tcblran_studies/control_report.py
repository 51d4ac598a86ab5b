"""The control study's files: `control.json` (the scores), `control.md`, `error_vs_time.npz` (each
controller's median error per step) and its figure (closed-loop trajectories against the reference,
error vs time, the errors relative to no control over initial states and seeds)."""

from __future__ import annotations

import io
import os

import numpy as np

from tcblran_jax import atomic
from tcblran_studies.tables import fmt, markdown_table

RESULTS = "control.json"
TABLE = "control.md"
FIGURE = "closed_loop"
SERIES = "error_vs_time.npz"  # each controller's median error per control step, beside the JSON (not committed)


def method_rows(results: dict) -> list[list]:
    """One table row per controller: error mean / median, relative to no control (median, q05-q95),
    bound violations, inner iterations and solve time per control step (median, p95)."""
    rows = []
    for name, m in results["methods"].items():
        rel = m["relative_to_none"]
        it, ms = m.get("iterations_per_step"), m.get("solve_ms")
        rows.append([name, m["error"]["mean"], m["error"]["median"], rel["median"],
                     f"{fmt(rel['q05'])}-{fmt(rel['q95'])}", m["bound_violations"],
                     "-" if it is None else f"{fmt(it['median'])} / {fmt(it['p95'])}",
                     "-" if ms is None else f"{fmt(ms['median'])} / {fmt(ms['p95'])}"])
    return rows


HEADER = ["controller", "error mean", "error median", "vs none (median)", "vs none (q05-q95)", "bound violations",
          "iterations / step (median / p95)", "solve ms (median / p95)"]


def table(results: dict) -> str:
    run = results["run"]
    title = (f"{results['task']} | {run['system']} {run['noise']} | model {run['model']} | data "
             f"{run['experiment'] or 'paper'} | H={results['mpc']['horizon']} | |u| <= {results['mpc']['u_max']:g} | "
             f"{results['num_ics']} initial states x {results['steps']} steps")
    note = "" if results.get("anchors", True) else ("\nThe oracle and the classical peers ran in the grid's study of "
                                                      "the first run trained on the same data.\n")
    if run.get("diverged"):
        note += f"\nThe run's {run['diverged']}.\n"
    return f"### {title}\n\n" + markdown_table(HEADER, method_rows(results)) + "\n" + note


def write_study(out_dir: str, results: dict, trajectories: dict, reference: np.ndarray) -> tuple[list[str], str]:
    """Write the study's JSON, Markdown and figure into `out_dir`; the paths written and the Markdown."""
    os.makedirs(out_dir, exist_ok=True)
    figure = [str(p) for p in closed_loop_figure(results, trajectories, reference, os.path.join(out_dir, FIGURE))]
    text = table(results)
    atomic.write_atomic(os.path.join(out_dir, TABLE), text)
    series = {name: np.asarray(m["error_vs_time_median"], np.float64) for name, m in results["methods"].items()}
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **series)
    atomic.write_bytes_atomic(os.path.join(out_dir, SERIES), buffer.getvalue())
    scores = results | {"methods": {name: {k: v for k, v in m.items() if k != "error_vs_time_median"}
                                    for name, m in results["methods"].items()}}
    atomic.write_json_atomic(os.path.join(out_dir, RESULTS), scores)  # last: its presence marks the study done
    return [os.path.join(out_dir, RESULTS), os.path.join(out_dir, TABLE), os.path.join(out_dir, SERIES), *figure], text


def closed_loop_figure(results: dict, trajectories: dict, reference: np.ndarray, stem: str):
    """Three panels: the first state of initial condition 0 under each controller against the
    reference; the median error vs time; box plots of the error relative to no control."""
    from matplotlib.figure import Figure  # matplotlib on first use: a refused study does not spend its second

    from tcblran_studies.plots import save_figure

    fig = Figure(figsize=(13, 3.8), layout="constrained")
    ax_x, ax_t, ax_b = fig.subplots(1, 3)
    steps = np.arange(reference.shape[1])
    ax_x.plot(steps, reference[0, :, 0], "k--", lw=1.5, label="reference")
    names = list(results["methods"])
    for i, name in enumerate(names):
        x = np.asarray(trajectories[name])
        x = x[0] if x.ndim == 4 else x  # member 0 of a per-seed controller
        ax_x.plot(steps, x[0, :, 0], color=f"C{i}", lw=1, label=name)
        ax_t.semilogy(steps[1:], results["methods"][name]["error_vs_time_median"], color=f"C{i}", lw=1, label=name)
    ax_x.set(xlabel="control step", ylabel="x_1 (initial state 0)", title="closed loop")
    ax_t.set(xlabel="control step", ylabel="error (median over initial states)", title="error vs time")
    free = np.asarray(results["methods"]["none"]["per_ic"], np.float64)  # (1, N)
    with np.errstate(invalid="ignore"):
        ratios = [(np.asarray(results["methods"][n]["per_ic"], np.float64) / free).ravel() for n in names]
    ax_b.boxplot([r[np.isfinite(r)] for r in ratios], tick_labels=names)
    ax_b.axhline(1.0, color="k", lw=0.8, ls=":")
    ax_b.set(ylabel="error / error without control", title="over initial states and seeds")
    ax_b.tick_params(axis="x", labelrotation=45)
    ax_x.legend(fontsize=7)
    return save_figure(fig, stem)
