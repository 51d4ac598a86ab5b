"""The benchmark's results as markdown tables (a pure function of `tcblran_bench.benchmark.run`'s dict)."""

from __future__ import annotations

from tcblran_studies.tables import fmt, markdown_table

CELLS = {"digits": 2, "fixed": True, "none": "-"}  # the benchmark's cells: two decimals, None as '-'


def md_table(header: list[str], rows: list[list]) -> str:
    """A markdown table of benchmark cells (`CELLS`)."""
    return markdown_table(header, rows, **CELLS)


def steps_table(name: str, steps: dict) -> str:
    """Step times of one setting: S seeds in one program vs a loop of S single-seed programs."""
    gflop = steps["step_gflop"]
    head = (f"### {name}: {steps['steps_per_epoch']} step(s)/epoch, {steps['epochs_per_call']} epochs/call, "
            f"single-seed compile {steps['single_compile']['compile_s']:.2f} s"
            + (f", {1e3 * gflop:.0f} MFLOP per seed-step (loss and gradient)" if gflop else ""))
    rows = [[r["seeds"], r["batching"], r["devices"], r["vmapped"]["median_ms"], r["vmapped"]["min_ms"],
             r["loop"]["median_ms"], r["ratio"], r["per_seed_ms"],
             gflop * r["seeds"] / (r["vmapped"]["median_ms"] / 1e3) if gflop else None,
             r["vmapped"]["compile_s"], r["vmapped"]["steps"], r["cpu"]["other_load"]] for r in steps["rows"]]
    return head + "\n\n" + md_table(
        ["S", "batching", "devices", "S seeds ms/step (median)", "min", "S x single loop ms/step", "ratio",
         "ms/seed-step", "GFLOP/s", "compile s", "timed steps", "other processes (cores)"], rows)


def real_table(real: dict) -> str:
    """The real training loop per setting."""
    rows = [[n, r["seeds"], r["epochs"], r["steps"], r["wall_s"], r["compile_s"], r["train_s"], r["other_compile_s"],
             r["rest_s"], r["checkpoints"], r["checkpoint_save_s"], r["train_ms_per_step"], r["all_in_ms_per_step"],
             r["loop_ms_per_step"], r["data_s"], r["eval_s"], r["peers_s"], r["results_s"], r["full_epoch_s"] * 1e3,
             r["full_all_in_ms_per_step"], r["full_run_s"], r["full_run_extrapolated"]] for n, r in real.items()]
    return ("### real training loop (`run_lib.train_and_evaluate` in a fresh process, the trainer's own phase timings)\n\n"
            "train wall = step compile + train + state init (its compile, mostly) + rest (metrics, checkpoints, "
            "placement, logging); all-in ms/step = (train wall - step compile) / steps; no-compile ms/step = "
            "(train + rest) / steps; results = the process start (imports) and the result files; a shorter run is extrapolated to the "
            "full one (compiles, data, evaluation and results once, the rest scaled)\n\n" + md_table(
                ["setting", "S", "epochs", "steps", "train wall s", "step compile s", "train s", "state init s",
                 "rest s", "ckpts", "s/ckpt", "train ms/step", "all-in ms/step", "no-compile ms/step", "data s",
                 "eval s", "peers s", "results s", "full run: ms/epoch incl. eval", "all-in ms/step", "wall s",
                 "extrapolated"], rows))


def measured_grid_line(measured: dict) -> str:
    """The measured `experiments.reproduce` run in one line."""
    return (f"measured `experiments.reproduce`: {measured['wall_s']:.1f} s = {measured['wall_s'] / 60:.2f} min, "
            f"{measured['runs']} runs, exit {measured['returncode']}; its runs' timing.json sums: "
            + ", ".join(f"{k} {v:.1f}" for k, v in measured["sums"].items())
            + f"; the rest (state init compiles, checkpoints, startup, figures, report) {measured['other_s']:.1f} s")


def grid_table(grid: dict) -> str:
    """The projected grid per cell."""
    rows = [[c["cell"], c["class"], c["steps"], c["data_s"], c.get("compile_s"), c.get("train_s"),
             c.get("loop_rest_s"), c["eval_s"], c["peers_s"], c.get("results_s"), c["total_s"]] for c in grid["cells"]]
    text = "### paper grid, projected\n\n" + md_table(
        ["cell", "step class", "steps", "data s", "compiles s", "train s", "loop rest s", "eval s", "peers s",
         "results s", "total s"], rows)
    text += (f"\n\nprojected: {grid['total_s']:.1f} s = {grid['total_s'] / 60:.2f} min for {grid['models']} models"
             f" (startup {grid['startup_s']:.1f} s; the final report and its figures not included)")
    if not grid["complete"]:
        text += f"; INCOMPLETE, no step class for {', '.join(grid['unprojected'])}"
    return text


def memory_line(mem: dict) -> str:
    """The memory probe in one line."""
    if "error" in mem:
        return f"### memory\n\n{mem['setting']} {mem['seeds']} seeds: failed: {mem['error']}"
    return (f"### memory\n\n{mem['setting']} {mem['seeds']} seeds ({mem['batching']}, {mem['devices']} devices): "
            f"peak RSS of the process {mem['peak_rss_mb']:.0f} MB (data build {mem['peak_rss_data_mb']:.0f} MB); "
            f"from after the data ({mem['rss_after_data_mb']:.0f} MB), compiling and running the program: "
            f"{fmt(mem['peak_rss_program_mb'], 0, fixed=True, none='-')} MB; XLA buffers "
            + ", ".join(f"{k.replace('_size_in_bytes', '')} {v:.1f} MB" for k, v in mem["xla_mb"].items()))


def format_report(results: dict) -> str:
    """The whole benchmark as markdown: machine, step times, real loop, data, grid, memory, targets."""
    m = results["machine"]
    parts = [f"## benchmark ({'quick' if results['quick'] else 'full'})",
             f"machine: {m['cpu']}, {m['cores']} cores, backend {m['backend']} x{m['device_count']} "
             f"({m['device_kind']}), jax {m['jax']}, jaxlib {m['jaxlib']}, flax {m['flax']}, optax {m['optax']}; "
             f"XLA_FLAGS={m['xla_flags']!r}; load avg {m['load_avg_start'][0]:.2f} -> {m['load_avg_end'][0]:.2f}"]
    busy = [f"{n} {c['other_load']:.2f}" for n, c in results["bench"].items() if (c["other_load"] or 0) > 0.1]
    if busy:
        parts.append("NOISY MACHINE: other processes kept cores busy (average cores) during " + ", ".join(busy))
    parts += [steps_table(n, s) for n, s in results["steps"].items()]
    if results["real"]:
        parts.append(real_table(results["real"]))
    parts.append("### dataset simulation (`build_dataset`)\n\n" + md_table(
        ["setting", "first call s", "second call s"],
        [[n, d["first_s"], d["second_s"]] for n, d in results["data"].items()]))
    if results.get("profile"):
        parts.append(profile_table(results["profile"], results["real"]))
    optional = {"grid": grid_table, "grid_measured": measured_grid_line, "memory": memory_line, "scale": scale_table,
                "startup": startup_table, "torch": torch_line}
    parts += [write(results[part]) for part, write in optional.items() if results.get(part)]  # parts run on request
    note = f"overrides {results['overrides']} in effect: not the paper settings\n\n" if results["overrides"] else ""
    parts.append("### targets\n\n" + note + md_table(
        ["target", "limit", "value", "met", "note"],
        [[t["target"], t["limit"], t["value"], t["met"], t["note"]] for t in results["targets"]]))
    return "\n\n".join(parts)


def untraced_us_per_kernel(profile: dict, real: dict | None) -> float | None:
    """The real (untraced) run's device time per kernel: its train ms/step x devices / kernels per step."""
    if not real or not profile["kernels_per_step"]:
        return None
    return 1e3 * real["train_ms_per_step"] * real["devices"] / profile["kernels_per_step"]


def profile_table(profiles: dict, real: dict) -> str:
    """The traced real loop per setting: device occupancy, the checkpoint writer, the kernels."""
    rows = []
    for name, p in profiles.items():
        busy = [f for f in p["device_busy_fraction"] if f is not None]
        top = ", ".join(f"{k} {100 * v:.0f} %" for k, v in list(p["kernel_share"].items())[:4])
        rows.append([name, p["steps"], p["train_s"], min(busy) if busy else None, p["writer_s"],
                     p["writer_during_train_s"], p["kernels_per_step"], p["kernel_mean_us"],
                     untraced_us_per_kernel(p, real.get(name)), top])
    return ("### profile: the real loop under `jax.profiler` (Python tracer off; the trace slows every kernel, so "
            "its shares and counts are the measurement, not its seconds)\n\n"
            "device busy = the least busy device's share of the train phase spent executing; writer = the "
            "checkpoint thread's seconds, and those while the devices trained; kernels per step over all devices; "
            "untraced us/kernel = the real run's train ms/step x devices / kernels per step\n\n" + md_table(
                ["setting", "steps", "train s (traced)", "device busy", "writer s", "writer during train s",
                 "kernels/step", "us/kernel (traced)", "us/kernel (untraced)", "kernel time by kind"], rows))


PHASES = ("startup_s", "data_s", "init_s", "compile_s", "train_s", "checkpoint_s", "metrics_s", "eval_s", "peers_s",
          "figures_s")


def startup_table(probe: dict) -> str:
    """The default run cold and warm: wall and the phases of its `timing.json`."""
    rows = [[label, r["wall_s"], *(r["timing"].get(k) for k in PHASES),
             r["wall_s"] - sum(r["timing"].get(k, 0.0) for k in PHASES)] for label, r in probe.items()]
    return ("### start-up: the default run (`python -m experiments.run`) in a fresh process\n\n"
            "cold: an empty persistent compilation cache; warm: the cache the cold run filled; "
            "startup = imports and Hydra, from `import experiments`; rest = the interpreter start, placement, the files "
            "and the exit\n\n"
            + md_table(["cache", "wall s", *(k.removesuffix("_s") + " s" for k in PHASES), "rest s"], rows))


def torch_line(torch: dict) -> str:
    """The PyTorch step (and the reference script, when run) in one line."""
    ms = ", ".join(f"{s} seed(s) {v:.2f} ms/step" for s, v in torch["ms_per_step"].items())
    text = f"### PyTorch {torch['torch']} ({torch['threads']} threads), seeds batched with bmm\n\n{ms}"
    if "reference" in torch:
        ref = torch["reference"]
        text += "; the reference script: " + ", ".join(f"{k} {v:.2f}" for k, v in ref.items() if k.endswith("_ms"))
    return text


def scale_table(scale: dict) -> str:
    """Peak memory and ms/step against the training samples (`tcblran_bench.scale`), and the line fitted to them."""
    rows = [[r["samples"], r["seeds"], r.get("error", "")] if "error" in r else
            [r["samples"], r["seeds"], f"streamed, {r['parts']} parts of {fmt(r['budget_mb'] / 2)} MB" if r["parts"]
             else "resident", r["data_mb"], r["series_mb"], r["peak_rss_mb"], r["ms_per_step"], r["steps_timed"]]
            for r in scale["rows"]]
    text = "### scale (`tcblran_bench.scale`)\n\n" + md_table(
        ["samples", "seeds", "data", "float64 as read MB", "series MB", "peak RSS MB", "ms/step", "steps timed"], rows)
    if scale.get("bytes_per_sample"):
        text += (f"\n\npeak RSS ~ {fmt(scale['base_mb'])} MB + {fmt(scale['bytes_per_sample'])} bytes x samples "
                 f"({scale['channels']} channels, 1 seed, resident)")
    return text
