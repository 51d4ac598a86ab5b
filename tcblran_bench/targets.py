"""The performance issues' targets (15 and 31), and each one's measured value in the benchmark's results dict."""

from __future__ import annotations

TARGETS = {  # issue 15's targets on a 2-core CPU, float32, and issue 31's (the last)
    "startup_cold_s": 12.0,  # the default run (`python -m experiments.run`), wall, empty compilation cache
    "startup_warm_s": 7.0,  # ... with the persistent compilation cache warm
    "real_vs_chunk_pendulum": 1.1,  # the real loop's ms/step (compiles excluded) over the chunk's alone
    "real_vs_chunk_vdp": 1.1,
    "real_vs_torch": 0.5,  # 10 pendulum seeds: the real loop's ms/step over PyTorch's bmm step
    "grid_s": 480.0,  # the full paper grid, wall
    "memory_mb": 2048.0,  # peak host RSS of the 20-seed VdP program
    "cold_outside_train": 2.5,  # the cold default run's wall outside its train phase, over that phase
}


def cold_outside_train(startup: dict) -> float | None:
    """The cold default run's seconds outside training (start-up, compiles, files) per second of training."""
    cold = startup.get("cold")
    if not cold:
        return None
    train_s = cold["timing"]["train_s"]
    return (cold["wall_s"] - train_s) / train_s


def default_rows(results: dict, name: str) -> list[dict]:
    """A setting's step-time rows under the real loop's batching (the first of the plan)."""
    rows = results["steps"][name]["rows"] if name in results["steps"] else []
    return [r for r in rows if r["batching"] == rows[0]["batching"]] if rows else []


def real_vs_chunk(results: dict, name: str) -> float | None:
    """The real loop's ms/step (compiles and state init excluded) over the compiled chunk's alone,
    for the real run's seed count and batching."""
    run = results["real"].get(name)
    row = next((r for r in default_rows(results, name) if run and r["seeds"] == run["seeds"]), None)
    return run["loop_ms_per_step"] / row["vmapped"]["median_ms"] if row else None


def real_vs_torch(results: dict) -> float | None:
    """The pendulum real loop's ms/step over the PyTorch step's for the same seed count."""
    run, torch = results["real"].get("pendulum"), results.get("torch")
    if not (run and torch):
        return None
    return run["loop_ms_per_step"] / torch["ms_per_step"][str(run["seeds"])]


def check_targets(results: dict) -> list[dict]:
    """Each target of the issue with its measured value and whether it is met (None: not measured)."""
    startup = results.get("startup", {})
    projected, measured = results.get("grid", {}), results.get("grid_measured", {})
    grid_measured = measured.get("wall_s") if measured.get("returncode") == 0 else None
    grid = grid_measured or (projected["total_s"] if projected.get("complete") else None)
    values = {
        "startup_cold_s": (startup.get("cold", {}).get("wall_s"), "wall of a fresh process"),
        "startup_warm_s": (startup.get("warm", {}).get("wall_s"), "wall of a fresh process"),
        "real_vs_chunk_pendulum": (real_vs_chunk(results, "pendulum"), "same run"),
        "real_vs_chunk_vdp": (real_vs_chunk(results, "vdp"), "same run"),
        "real_vs_torch": (real_vs_torch(results), "same run"),
        "grid_s": (grid, "measured" if grid_measured else "projected"),
        "memory_mb": (results.get("memory", {}).get("peak_rss_mb"), "whole process, data build included"),
        "cold_outside_train": (cold_outside_train(startup), "wall of a fresh process over its train phase"),
    }
    return [{"target": k, "limit": TARGETS[k], "value": v, "met": None if v is None else bool(v <= TARGETS[k]),
             "note": note if v is not None else "not measured"} for k, (v, note) in values.items()]
