"""Measuring instruments of the benchmark: the machine, CPU noise, wall time, the run log, memory.

Each is independent of what is measured: the benchmark (`tcblran_bench.benchmark`) composes them;
the phases of a training run are timed by the trainer itself (`timing.json`).
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import resource
import subprocess
import sys
import time

import jax

from tcblran_studies.machine import cpu_model, usable_cores


def _version(module: str) -> str | None:
    """A module's `__version__` (None if it is missing)."""
    try:
        return __import__(module).__version__
    except (ImportError, AttributeError):
        return None


def machine_info() -> dict:
    """CPU, cores, backend, devices and library versions of this process."""
    devices = jax.devices()
    return {
        "cpu": cpu_model(), "cores": usable_cores(), "cpu_count": os.cpu_count(),
        "backend": jax.default_backend(), "device_count": len(devices),
        "device_kind": devices[0].device_kind, "platform": platform.platform(),
        "python": platform.python_version(), "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "x64": bool(jax.config.jax_enable_x64),
        **{name: _version(name) for name in ("jax", "jaxlib", "flax", "optax", "numpy")},
        "load_avg_start": list(os.getloadavg()),
    }


def _proc_stat_busy_s() -> float | None:
    """Core-seconds the whole machine has spent busy since boot (/proc/stat; None off Linux)."""
    try:
        with open("/proc/stat") as f:
            fields = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    return (sum(fields[:8]) - idle) / os.sysconf("SC_CLK_TCK")


def _own_cpu_s() -> float:
    """CPU seconds (user + system, all threads) this process and its finished subprocesses have used."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


@contextlib.contextmanager
def cpu_meter():
    """A dict filled on exit with wall, own CPU and other processes' CPU seconds (a noise check)."""
    out = {}
    t0, own0, busy0 = time.perf_counter(), _own_cpu_s(), _proc_stat_busy_s()
    yield out
    wall, own, busy = time.perf_counter() - t0, _own_cpu_s() - own0, _proc_stat_busy_s()
    other = None if busy is None or busy0 is None else max(busy - busy0 - own, 0.0)
    out |= {"wall_s": wall, "own_cpu_s": own, "other_cpu_s": other,
            "other_load": None if other is None else other / wall}


def timed(fn, *args, **kwargs):
    """`(fn(*args, **kwargs), wall seconds)`."""
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


def read_text(path: str) -> str:
    """The text of a file."""
    with open(path) as f:
        return f.read()


def rss_mb() -> float:
    """This process's peak RSS since it started, in MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def status_mb(field: str) -> float | None:
    """`VmRSS`/`VmHWM` of /proc/self/status in MiB (None off Linux)."""
    try:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) / 1024.0 for line in f if line.startswith(field + ":"))
    except (OSError, StopIteration):
        return None


def reset_peak_rss() -> bool:
    """Reset the kernel's RSS high-water mark (VmHWM) to the current RSS; False where unsupported."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def in_fresh_process(module: str, function: str, args: list, cwd: str):
    """`tcblran_bench.<module>.<function>(*args)` in a fresh Python (the same XLA_FLAGS), so that its
    peak RSS is its own; it prints its JSON-able result. `(result, process)`: the result is None
    where the process failed (its `stderr` and `returncode` say how)."""
    code = (f"import experiments, json, sys; from tcblran_bench import {module}; "
            f"print(json.dumps({module}.{function}(*json.loads(sys.argv[1]))))")
    proc = subprocess.run([sys.executable, "-c", code, json.dumps(args)], cwd=cwd, capture_output=True, text=True)
    if proc.returncode:
        return None, proc
    return json.loads(proc.stdout.strip().splitlines()[-1]), proc
