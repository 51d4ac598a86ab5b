"""Benchmark of the MPC: one compiled solve (median, p95) and closed-loop throughput per solver and
controller, with the closed-loop quality that decides between the solvers; and the wall time of a
full table, every controller of one setting at the study's full size.

`python -m experiments.benchmark_control run_dir=RUN [table_runs=[RUN,...]] [json=PATH]` (any
finished runs; the numbers in docs/control.md come from the grid's paper-regime pendulum runs).
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from tcblran_bench.instruments import machine_info
from tcblran_jax import control as control_lib
from tcblran_jax.control import MPC, Solver
from tcblran_jax.control import mpc as mpc_lib
from tcblran_studies import control as study_lib
from tcblran_studies import control_grid, control_report

# The default, and both solvers at the same three iterations (the comparison that chose `sqp`).
VARIANTS = ((Solver.sqp, MPC().iterations), (Solver.sqp, 3), (Solver.lm, 3))


def _named(problem: study_lib.Problem, model_name: str) -> dict:
    """The study's controllers under benchmark names: the run's model as `model`, and its seed
    median ensemble (`model_median`) whatever the run's own ensemble setting."""
    out = {k: v for k, v in problem.controllers.items() if k in ("oracle", "edmdc", "bilinear_edmd")}
    out["model"] = problem.controllers[model_name]
    out["model_median"] = control_lib.learned_predictor(problem.model, problem.plant.state_basis, "median")
    return out


def measure(run_dir: str, *, steps: int = 60, solves: int = 200, seeds: int = 3) -> list[dict]:
    """For each solver variant and controller: solve ms (one model, one state), closed-loop wall and
    solves per second over the test initial states x `seeds` members x `steps`, and the loops' scores."""
    rows = []
    for solver, iterations in dict.fromkeys(VARIANTS):  # once each, should the default be one of the others
        for task in control_lib.Task:
            mpc = MPC(solver=solver, iterations=iterations)
            setting = study_lib.Setting(control_lib.Task(task), mpc, steps=steps, seeds=seeds)
            problem = study_lib.problem(run_dir, setting)
            model_name = next(k for k, v in problem.controllers.items() if v.members is not None)
            free = control_lib.free_response(problem.plant, problem.x0, steps)
            free_error, _ = control_lib.task_errors(task, free, problem.reference)
            for name, predictor in _named(problem, model_name).items():
                row = _row(setting, problem, name, predictor, free_error, solves) | {
                    "solver": str(solver), "iterations": iterations, "task": str(task)}
                if (solver, iterations) == VARIANTS[0]:
                    row["parts_ms"] = solve_parts(setting.mpc, problem, predictor)
                rows.append(row)
    return rows


def full_tables(table_runs: list[str]) -> list[dict]:
    """Per task, the wall seconds of one setting's full table as the grid runs it: every run's study
    (all test initial states, all model seeds, the whole test trajectory, the default controller),
    with the oracle and the peers once, compilation included."""
    make = lambda task, u_max: study_lib.Setting(control_lib.Task(task), MPC(u_max=u_max))  # noqa: E731
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for task in map(str, control_lib.Task):
            start = time.perf_counter()
            control_grid.run_studies(tmp, "table", task, table_runs, make, log=lambda _: None)
            wall = time.perf_counter() - start
            studies = [_study_size(control_grid.study_dir(tmp, "table", r, task)) | {"run_dir": r} for r in table_runs]
            out.append({"task": task, "wall_s": wall, "studies": studies})
    return out


def _study_size(study_dir: str) -> dict:
    """A written study's wall seconds, size and closed loops per controller."""
    with open(os.path.join(study_dir, control_report.RESULTS)) as f:
        r = json.load(f)
    loops = {name: int(np.size(m["per_ic"])) for name, m in r["methods"].items()}
    return {"wall_s": r["wall_s"], "num_ics": r["num_ics"], "steps": r["steps"], "loops": loops}


def results(run_dir: str | None, table_runs: list[str], **sizes) -> dict:
    """The benchmark's JSON: the machine, the solver rows of `run_dir` and the full tables of `table_runs`."""
    return {"machine": machine_info(), "backend": jax.default_backend(), "devices": len(jax.local_devices()),
            "run_dir": run_dir, "steps": sizes.get("steps"), "rows": measure(run_dir, **sizes) if run_dir else [],
            "tables": full_tables(table_runs) if table_runs else []}


def _row(setting, problem, name, predictor, free_error, solves: int) -> dict:
    control_lib.closed_loop(setting.mpc, predictor, problem.plant, problem.x0, problem.reference)  # compile
    x, scores = study_lib.run_controller(dataclasses.replace(setting, timed_solves=solves), problem, predictor,
                                         free_error)
    loops, steps = int(np.prod(x.shape[:-2])), x.shape[-2] - 1
    return {"controller": name, "loops": loops, "loop_wall_s": scores["loop_wall_s"],
            "solves_per_s": loops * steps / scores["loop_wall_s"],
            "relative_to_none_median": scores["relative_to_none"]["median"], "solve_ms": scores["solve_ms"]}


def solve_parts(mpc: MPC, problem: study_lib.Problem, predictor, repeats: int = 200) -> dict:
    """Median ms of the pieces of an `sqp` solve (one model, the first state, the zero plan): the
    residuals with their Jacobian, the box QP, and one residual evaluation. A solve of n iterations
    is n of the first two and one of the last, fused into one program."""
    if predictor.members is not None:
        predictor = predictor.member(0)
    H, m = mpc.horizon, predictor.input_dim
    with jax.enable_x64(True):
        y = jnp.asarray(problem.x0[0] @ problem.plant.state_basis.T)
        target, scored = jnp.asarray(problem.reference[0, 1:H + 1]), jnp.ones(H)
        u, u_prev = jnp.zeros(H * m), jnp.zeros(m)
        first_state = (y, target, scored, u_prev)  # the residuals' arguments after the predictor
        residual = lambda p, v: mpc_lib.residuals(mpc, p, *first_state, v.reshape(H, m))  # noqa: E731
        jacobian = jax.jit(lambda p, v: mpc_lib.linearised_residuals(mpc, p, *first_state, v.reshape(H, m)))
        qp = jax.jit(lambda jac, r, v: mpc_lib.gauss_newton_step(mpc, jac, r, v))
        jac, r = jacobian(predictor, u)
        pieces = {"jacobian": (jacobian, predictor, u), "qp": (qp, jac, r, u), "residual": (jax.jit(residual), predictor, u)}
        return {name: _median_ms(f, args, repeats) for name, (f, *args) in pieces.items()}


def _median_ms(f, args, repeats: int) -> float:
    jax.block_until_ready(f(*args))  # compile
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(f(*args))
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def table(results: dict) -> str:
    from tcblran_studies.tables import markdown_table

    header = ["solver", "iterations", "task", "controller", "loops", "solve ms median", "solve ms p95", "solves/s in the loop",
              "error vs none (median)", "ms: Jacobian / QP / residual"]
    parts = lambda r: " / ".join(f"{r['parts_ms'][k]:.2f}" for k in ("jacobian", "qp", "residual")) if "parts_ms" in r else ""  # noqa: E731
    rows = [[r["solver"], r["iterations"], r["task"], r["controller"], r["loops"], r["solve_ms"]["median"], r["solve_ms"]["p95"],
             r["solves_per_s"], r["relative_to_none_median"], parts(r)] for r in results["rows"]]
    tables = [[t["task"], len(t["studies"]), sum(n for s in t["studies"] for k, n in s["loops"].items() if k != "none"),
               t["studies"][0]["steps"], t["wall_s"]] for t in results["tables"]]
    return "\n\n".join(markdown_table(h, r) for h, r in ((header, rows),
                                                         (["full table: task", "studies", "closed loops", "steps", "wall s"], tables)) if r)
