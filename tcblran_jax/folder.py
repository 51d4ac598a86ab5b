"""A run owns its folder: an exclusive lock while it runs, and no finished run replaced unasked.

The lock is an advisory OS file lock (`filelock`: `flock` on POSIX, `msvcrt` on Windows) on
`<folder>/.lock`. The operating system drops it when the process ends, however it ends, so a crash
leaves no stale lock; `.lock.owner` names the holder (host and PID) for the error message.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket

import filelock

from tcblran_jax import checkpoint as ckpt_lib
from tcblran_jax.config import ConfigError

LOCK = ".lock"
OWNER = ".lock.owner"


def prepare(out_dir: str) -> None:
    """Create `out_dir`; a path that is a file, or cannot be created, is a `ConfigError`."""
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise ConfigError(f"run.out_dir={out_dir!r} is a file, not a folder")
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"run.out_dir={out_dir!r} cannot be created: {err.strerror}") from None
    if not os.access(out_dir, os.W_OK | os.X_OK):
        raise ConfigError(f"run.out_dir={out_dir!r} is not writable")


@contextlib.contextmanager
def owned(out_dir: str):
    """Hold `out_dir`'s lock for the duration; a folder in use by another process is a `ConfigError`."""
    lock = _lock(out_dir)
    try:
        lock.acquire()
    except filelock.Timeout:
        raise ConfigError(f"{out_dir} is in use by another run ({_holder(out_dir)}); wait for it to end") from None
    try:
        ckpt_lib.write_atomic(os.path.join(out_dir, OWNER), json.dumps({"host": socket.gethostname(), "pid": os.getpid()}))
        yield
    finally:
        lock.release()


def in_use(folder: str) -> bool:
    """Whether another process holds `folder`'s run lock now."""
    if not os.path.exists(os.path.join(folder, LOCK)):
        return False
    lock = _lock(folder)
    try:
        lock.acquire()
    except filelock.Timeout:
        return True
    lock.release()
    return False


def check_output(output: str, sources: tuple[str, ...]) -> None:
    """Refuse an output file that is a folder, would overwrite one of `sources`, or lies in a run
    folder in use (predict's and export's outputs)."""
    if os.path.isdir(output):
        raise ConfigError(f"output={output!r} is a folder; name a file")
    real = os.path.realpath(output)
    for source in sources:
        if os.path.exists(source) and real == os.path.realpath(source):
            raise ConfigError(f"output={output!r} is also an input; name another file")
    if in_use(os.path.dirname(os.path.abspath(output))):
        raise ConfigError(f"output={output!r} lies in a run folder that a run is using")


def _lock(folder: str) -> filelock.FileLock:
    """`folder`'s run lock, not yet acquired; acquiring it fails at once when it is held."""
    return filelock.FileLock(os.path.join(folder, LOCK), timeout=0, thread_local=False)


def _holder(out_dir: str) -> str:
    owner = ckpt_lib.read_json(os.path.join(out_dir, OWNER))
    return f"host {owner['host']}, pid {owner['pid']}" if {"host", "pid"} <= set(owner) else "holder unknown"


def claim(out_dir: str, is_this_run, *, results: str, produced: tuple[str, ...], overwrite: bool) -> None:
    """Make `out_dir` this run's: `overwrite` clears what an earlier run `produced` there; otherwise
    a finished run (its `results` file) that `is_this_run(record)` rejects, or an unreadable one, is
    refused.

    A rerun of the same config only re-evaluates the finished run.
    """
    if overwrite:
        for name in produced:
            target = os.path.join(out_dir, name)
            if os.path.isdir(target):
                shutil.rmtree(target)
            elif os.path.exists(target):
                os.unlink(target)
        return
    path = os.path.join(out_dir, results)
    if not os.path.exists(path):
        return
    try:
        with open(path) as f:
            same = is_this_run(json.load(f))
    except (OSError, ValueError, KeyError, TypeError):
        raise ConfigError(f"{path} is unreadable; pass run.overwrite=true to replace the run") from None
    if not same:
        raise ConfigError(f"{out_dir} holds a finished run of another config; pass run.overwrite=true to replace it")
