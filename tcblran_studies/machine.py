"""The machine a result came from: CPU model and usable cores (standard library only: importing this
starts no JAX, so the entry points can size XLA's host devices with it)."""

from __future__ import annotations

import os
import platform


def usable_cores() -> int:
    """The cores this process may run on (its affinity on Linux, the CPU count elsewhere)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (the platform's processor string elsewhere)."""
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()
