"""A run owns its folder: an exclusive lock while it runs, no finished run replaced unasked, and
nothing in it touched that the project did not write.

The lock is an advisory OS file lock (`filelock`: `flock` on POSIX, `msvcrt` on Windows) on
`<folder>/.lock`. The operating system drops it when the process ends, however it ends, so a crash
leaves no stale lock; while it is held, `.lock.owner` names the holder (host and PID) for the error
message.

`manifest.json` lists the entries the project's runs wrote into the folder (`claim`: what a run
may take and remove). The outputs of predict, export and control go in a run folder only as the
command's documented default (`check_output`).
"""

from __future__ import annotations

import contextlib
import glob
import json
import os
import socket

import filelock

from tcblran_jax import atomic
from tcblran_jax import checkpoint as ckpt_lib
from tcblran_jax.config import ConfigError
from tcblran_jax.loading import RESULTS

LOCK = ".lock"
OWNER = ".lock.owner"
MANIFEST = "manifest.json"  # the entries the project's runs wrote into the folder (see `claim`)
BOOKKEEPING = (LOCK, OWNER, MANIFEST)  # the folder's own files: never removed, never another's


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
    """Hold `out_dir`'s lock for the duration; a folder in use by another process is a `ConfigError`.

    `.lock.owner` names the holder while it holds the lock; on release what was there before is put
    back, so a process refused under the lock leaves the folder as it found it.
    """
    lock = _lock(out_dir)
    try:
        lock.acquire()
    except filelock.Timeout:
        raise ConfigError(f"{out_dir} is in use by another run ({_holder(out_dir)}); wait for it to end") from None
    except OSError as err:  # e.g. a `.lock` that is a symbolic link: filelock does not follow it
        raise ConfigError(f"{os.path.join(out_dir, LOCK)} cannot be locked ({err.strerror}); remove it") from None
    owner = os.path.join(out_dir, OWNER)
    previous = _read_bytes(owner)
    try:
        atomic.write_atomic(owner, json.dumps({"host": socket.gethostname(), "pid": os.getpid()}))
        yield
    finally:
        try:
            _put_back(owner, previous)
        finally:
            lock.release()


def _read_bytes(path: str) -> bytes | None:
    try:
        with open(path, "rb") as f:
            return f.read()
    except FileNotFoundError:
        return None


def _put_back(path: str, data: bytes | None) -> None:
    """Make `path` hold `data` again (None: no file)."""
    if data is None:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
    else:
        atomic.write_bytes_atomic(path, data)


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


def check_output(output: str, sources: tuple[str, ...], *, default: str | None = None) -> None:
    """Refuse an output file (predict's, export's, control's) that is a folder, would overwrite one of
    `sources`, or lies in a run folder, at any depth: one in use, or any other but as the command's
    documented `default` output."""
    if os.path.isdir(output):
        raise ConfigError(f"output={output!r} is a folder; name a file")
    real = os.path.realpath(output)
    for source in sources:
        if os.path.exists(source) and real == os.path.realpath(source):
            raise ConfigError(f"output={output!r} is also an input; name another file")
    landing = _landing(output)
    run = run_folder_of(landing)
    if run is None:
        return
    if in_use(run):
        raise ConfigError(f"output={output!r} lies in a run folder that a run is using")
    if default is None or landing != _landing(default):
        raise ConfigError(f"output={output!r} lies in the run folder {run}, which holds only what the project "
                          "writes there; name a file outside it")


def check_new(output: str, overwrite: bool) -> None:
    """Refuse an `output` that exists (a file or a link) unless `overwrite`: a command replaces a file
    only when asked to."""
    if os.path.lexists(output) and not overwrite:
        raise ConfigError(f"output={output!r} exists; pass overwrite=true to replace it")


def _landing(path: str) -> str:
    """Where a write to `path` lands: its folder's real path (links resolved), then its name (an
    atomic write replaces a link there, never what it points to)."""
    return os.path.join(os.path.realpath(os.path.dirname(os.path.abspath(path))), os.path.basename(path))


def run_folder_of(path: str) -> str | None:
    """The run folder that `path` lies in, at any depth: the nearest folder above it holding
    results.json, a manifest, a held lock's owner record or the project's checkpoints; None if there
    is none. (A bare `.lock` is no sign: other programs, pytest's temporary folders among them, make
    one.)"""
    folder = os.path.dirname(path)
    while not _is_run_folder(folder):
        parent = os.path.dirname(folder)
        if parent == folder:
            return None
        folder = parent
    return folder


def _is_run_folder(folder: str) -> bool:
    if any(os.path.lexists(os.path.join(folder, name)) for name in (RESULTS, MANIFEST, OWNER)):
        return True
    return bool(glob.glob(os.path.join(glob.escape(folder), ckpt_lib.CHECKPOINTS, "*", ckpt_lib.DIGEST)))


def is_new_and_empty(out_dir: str, since: float) -> bool:
    """Whether `out_dir` is empty and was made at or after `since` (a `time.time()`): the folder
    Hydra made for this process's job, not one of the user's."""
    try:
        return not os.listdir(out_dir) and os.stat(out_dir).st_ctime >= since
    except OSError:
        return False


def remove_left_behind(out_dir: str) -> None:
    """Remove a folder this process made (`is_new_and_empty` when its job started) once its run was
    refused: the lock the refused run left in it (locks are taken without waiting, so nobody waits
    on it) and the folder, when nothing else is there; else leave everything as it is."""
    with contextlib.suppress(OSError):
        if set(os.listdir(out_dir)) <= {LOCK}:
            with contextlib.suppress(FileNotFoundError):
                os.remove(os.path.join(out_dir, LOCK))
            os.rmdir(out_dir)


def _lock(folder: str) -> filelock.FileLock:
    """`folder`'s run lock, not yet acquired; acquiring it fails at once when it is held."""
    return filelock.FileLock(os.path.join(folder, LOCK), timeout=0, thread_local=False)


def _holder(out_dir: str) -> str:
    owner = atomic.read_json(os.path.join(out_dir, OWNER))
    return f"host {owner['host']}, pid {owner['pid']}" if {"host", "pid"} <= set(owner) else "holder unknown"
