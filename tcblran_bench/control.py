"""Benchmark of the MPC: one compiled solve (median, p95) and closed-loop throughput per solver and
controller, with the closed-loop quality that decides between the solvers.

`python -m experiments.benchmark_control run_dir=RUN [json=PATH]` (any finished run; the numbers
in docs/control.md come from the default pendulum run, `python -m experiments.run`).
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from tcblran_bench.instruments import machine_info
from tcblran_jax import control as control_lib
from tcblran_jax.control import MPC, Solver
from tcblran_jax.control import mpc as mpc_lib
from tcblran_studies import control as study_lib


def _named(problem: study_lib.Problem, model_name: str) -> dict:
    """The study's controllers under benchmark names: the run's model as `model`, and its seed
    median ensemble (`model_median`) whatever the run's own ensemble setting."""
    out = {k: v for k, v in problem.controllers.items() if k in ("oracle", "edmdc", "bilinear_edmd")}
    out["model"] = problem.controllers[model_name]
    out["model_median"] = control_lib.learned_predictor(problem.model, problem.plant.state_basis, "median")
    return out


def measure(run_dir: str, *, steps: int = 60, solves: int = 200, seeds: int = 3) -> dict:
    """For each solver and controller: solve ms (one model, one state), closed-loop wall and
    solves per second over the test initial states x `seeds` members x `steps`, and the loops' scores."""
    rows = []
    for solver in Solver:
        for task in control_lib.Task:
            setting = study_lib.Setting(control_lib.Task(task), MPC(solver=solver), steps=steps, seeds=seeds)
            problem = study_lib.problem(run_dir, setting)
            model_name = next(k for k, v in problem.controllers.items() if v.members is not None)
            free = control_lib.free_response(problem.plant, problem.x0, steps)
            free_error, _ = control_lib.task_errors(task, free, problem.reference)
            for name, predictor in _named(problem, model_name).items():
                row = _row(setting, problem, name, predictor, free_error, solves) | {"solver": str(solver),
                                                                                     "task": str(task)}
                if solver == Solver.sqp:
                    row["parts_ms"] = solve_parts(setting.mpc, problem, predictor)
                rows.append(row)
    return {"machine": machine_info(), "backend": jax.default_backend(), "devices": len(jax.local_devices()),
            "run_dir": run_dir, "steps": steps, "rows": rows}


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

    header = ["solver", "task", "controller", "loops", "solve ms median", "solve ms p95", "solves/s in the loop",
              "error vs none (median)", "ms: Jacobian / QP / residual"]
    parts = lambda r: " / ".join(f"{r['parts_ms'][k]:.2f}" for k in ("jacobian", "qp", "residual")) if "parts_ms" in r else ""  # noqa: E731
    rows = [[r["solver"], r["task"], r["controller"], r["loops"], r["solve_ms"]["median"], r["solve_ms"]["p95"],
             r["solves_per_s"], r["relative_to_none_median"], parts(r)] for r in results["rows"]]
    return markdown_table(header, rows)
