"""A profile of the real training loop: where its seconds go, from a `jax.profiler` trace.

The run (`run_lib.train_and_evaluate`, in a fresh process: `real_loop.timed_run`) is traced with
the Python tracer off. The trainer's phases are `TraceAnnotation`s named `phase:NAME`
(`trainer.PhaseClock`), the checkpoint writer's saves `checkpoint:write`. From the trace this
module measures:

- how busy the devices are inside the `train` phase (a host stall shows as idle device time);
- how long the checkpoint writer ran while the devices trained (it shares the cores);
- the kernels the step is made of: how many per step, their mean length, and the time by kind.

Reading the trace is `jax.profiler.ProfileData`; everything after that works on plain
`(start_ns, end_ns, name)` tuples, so it is tested without a trace.
"""

from __future__ import annotations

import collections
import dataclasses
import glob
import os
import re
import tempfile

from tcblran_bench.real_loop import timed_run
from tcblran_jax import config as config_lib
from tcblran_jax import trainer as trainer_lib

Event = tuple[int, int, str]  # start ns, end ns, name
PHASE, WRITER = "phase:", "checkpoint:write"
KERNEL = re.compile(r"^[a-z][a-z0-9_\-]*(\.\d+)?$")  # an HLO instruction's name ('dot.12', 'ynn_fusion')
DEVICE_LINE = "tf_XLAPjRtCpuClient"  # on CPU, one such thread per host device runs its executions


def union_ns(intervals) -> int:
    """Nanoseconds covered by the union of `(start, end)` intervals."""
    total, end = 0, None
    for a, b in sorted(intervals):
        if end is None or a > end:
            total, end = total + (b - a), b
        elif b > end:
            total, end = total + (b - end), b
    return total


def clipped(intervals, windows) -> list[tuple[int, int]]:
    """The parts of `intervals` that lie inside any of `windows` (each a `(start, end)`)."""
    out = []
    for a, b in intervals:
        for lo, hi in windows:
            if min(b, hi) > max(a, lo):
                out.append((max(a, lo), min(b, hi)))
    return out


def by_nesting(event: Event) -> tuple[int, int]:
    """Sort key of one thread's events: by start, an enclosing event before those it encloses."""
    return event[0], -event[1]


def outermost(events: list[Event]) -> list[Event]:
    """The events of one thread not nested inside an earlier one (sorted by start)."""
    out, end = [], None
    for e in sorted(events, key=by_nesting):
        if end is None or e[0] >= end:
            out.append(e)
            end = e[1]
    return out


def leaves(events: list[Event]) -> list[Event]:
    """The events of one thread with none of the others nested inside them."""
    events = sorted(events, key=by_nesting)
    return [e for i, e in enumerate(events) if i + 1 == len(events) or events[i + 1][0] >= e[1]]


def clipped_events(events: list[Event], windows) -> list[Event]:
    """The events that start inside one of `windows`."""
    return [e for e in events if any(lo <= e[0] < hi for lo, hi in windows)]


def kernel_kind(name: str) -> str:
    """A kernel's kind: its HLO name without the instruction number ('dot.12' -> 'dot')."""
    return re.sub(r"\.\d+$", "", name)


def summarize(lines: dict[str, list[Event]], steps: int) -> dict:
    """The profile of one traced run: `lines` maps each thread to its events; `steps` is the
    number of optimiser steps the trace's `train` phases ran."""
    events = {e for line in lines.values() for e in line}  # a span seen on two lines counts once
    phases = collections.defaultdict(list)
    for a, b, name in sorted(events):
        if name.startswith(PHASE):
            phases[name[len(PHASE):]].append((a, b))
    train = phases.get("train", [])
    train_s = sum(b - a for a, b in train) / 1e9
    devices = [outermost([e for e in line if e[1] > e[0]]) for name, line in lines.items() if name.startswith(DEVICE_LINE)]
    busy = [union_ns(clipped([(a, b) for a, b, _ in d], train)) / 1e9 for d in devices]
    kernels = clipped_events([e for line in lines.values() for e in leaves(
        [e for e in line if e[1] > e[0] and KERNEL.match(e[2])])], train)
    by_kind = collections.Counter()
    for a, b, name in kernels:
        by_kind[kernel_kind(name)] += (b - a) / 1e9
    kernel_s = sum(by_kind.values())
    writes = [(a, b) for a, b, name in events if name == WRITER]
    return {
        "phases_s": {name: sum(b - a for a, b in iv) / 1e9 for name, iv in phases.items()},
        "train_s": train_s, "steps": steps,
        "device_busy_s": busy, "device_busy_fraction": [s / train_s if train_s else None for s in busy],
        "writer_s": sum(b - a for a, b in writes) / 1e9,
        "writer_during_train_s": union_ns(clipped(writes, train)) / 1e9,
        "kernels_per_step": len(kernels) / steps if steps else None,
        "kernel_mean_us": 1e6 * kernel_s / len(kernels) if kernels else None,
        "kernel_s": kernel_s,
        "kernel_share": {k: s / kernel_s for k, s in by_kind.most_common(10)} if kernel_s else {},
    }


def read_trace(trace_dir: str) -> dict[str, list[Event]]:
    """Every host thread's events in the trace written under `trace_dir` (threads of the same
    name kept apart by their line id)."""
    from jax.profiler import ProfileData

    (path,) = glob.glob(os.path.join(trace_dir, "plugins", "profile", "*", "*.xplane.pb"))
    host = ProfileData.from_file(path).find_plane_with_name("/host:CPU")
    lines = {}
    for i, line in enumerate(host.lines):
        lines[f"{line.name}#{i}"] = [(int(e.start_ns), int(e.end_ns), e.name) for e in line.events]
    return lines


def profile_config(cfg: config_lib.Config, epochs: int) -> config_lib.Config:
    """`cfg` shortened to `epochs` epochs and without the classical peers: tracing slows every
    small op, and the peers' many small programs would take longer than the training traced."""
    return config_lib.validate(dataclasses.replace(cfg, peers=[], train=dataclasses.replace(cfg.train, epochs=epochs,
                                                                                             steps=None)))


def profiled_run(cfg: config_lib.Config) -> dict:
    """`run_lib.train_and_evaluate` of `cfg` traced in a fresh process (`real_loop.timed_run`),
    summarized; with the run's own `timing.json`. The trace slows every kernel, so its shares and
    counts are what it measures, not its seconds."""
    with tempfile.TemporaryDirectory(prefix="tcblran-profile-") as trace_dir:
        timing, _ = timed_run(cfg, trace_dir=trace_dir)
        steps = trainer_lib.num_epochs(cfg, timing["steps_per_epoch"]) * timing["steps_per_epoch"]
        return summarize(read_trace(trace_dir), steps) | {"timing": timing}
