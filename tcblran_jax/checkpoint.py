"""Orbax checkpoints of the stacked training state, each verified by a digest."""

from __future__ import annotations

import concurrent.futures
import hashlib
import importlib
import logging
import os
import re
import shutil
from typing import Any

import jax
import numpy as np

from tcblran_jax.atomic import STORAGE_ERRORS, WHAT_TO_DO, storage_failure, write_atomic
from tcblran_jax.failures import WriteFailed

# Orbax reports through absl's logger: every save at INFO, read-only readers at WARNING, a failed
# write at ERROR with a traceback. What matters reaches the caller as an exception, which this
# module turns into one line of its own (`WriteFailed`).
logging.getLogger("absl").setLevel(logging.CRITICAL)


def _orbax():
    """`orbax.checkpoint`, imported on first use (as `pieces.optimizers._optax`): half a second that
    a refused command, and every tool that reads no checkpoint, does not spend starting."""
    return importlib.import_module("orbax.checkpoint")


CHECKPOINTS = "checkpoints"  # a run folder's checkpoint folder
DIGEST = "tcblran.sha256"  # in each step folder: the SHA-256 of every other file in it
UNREADABLE = "checkpoints.unreadable"  # beside the checkpoints: the ones set aside


def folder_digest(folder: str) -> str:
    """SHA-256 over the relative paths and bytes of every file under `folder` but the digest."""
    h = hashlib.sha256()
    for root, dirs, names in os.walk(folder):
        dirs.sort()
        for name in sorted(names):
            path = os.path.join(root, name)
            if os.path.relpath(path, folder) == DIGEST:
                continue
            h.update(os.path.relpath(path, folder).encode() + b"\0")
            with open(path, "rb") as f:
                h.update(hashlib.sha256(f.read()).digest())
    return h.hexdigest()


def _orbax_storage_failure(err: Exception, directory: str) -> WriteFailed | None:
    """Orbax's (tensorstore's) error for a failed write, which names the OS error only in its text
    (`[os_error_code='28']`), as a `WriteFailed`; None for any other error."""
    if isinstance(err, OSError):
        failure = storage_failure(err, directory)
        return failure if isinstance(failure, WriteFailed) else None
    code = re.search(r"os_error_code='?(\d+)", str(err))
    if code is None or int(code[1]) not in STORAGE_ERRORS:
        return None
    return WriteFailed(int(code[1]), f"cannot write a checkpoint in {directory}: {os.strerror(int(code[1]))}; {WHAT_TO_DO}")


def _abstract(like: Any) -> Any:
    """Zeros in the shapes and dtypes of `like`: what orbax restores into."""
    return jax.tree.map(lambda x: np.zeros(np.shape(x), np.asarray(x).dtype), like)


def _cast_like(like: Any, tree: Any) -> Any:
    return jax.tree.map(lambda ref, x: np.asarray(x, dtype=np.asarray(ref).dtype), like, tree)


class Checkpoints:
    """An orbax `CheckpointManager` keyed by epoch, holding `{"state", "meta"}`.

    `save` returns once the arrays are copied to host memory; a background thread then runs
    orbax's synchronous save and records a digest of the files, while training goes on. Every
    other method, and the next save, first waits for it (and raises what it raised). Orbax
    writes each step to a temporary directory and renames it, so a killed save leaves nothing
    that `latest` returns. Orbax does not checksum what it restores, so each save records a
    digest of its files and `restore` refuses a checkpoint whose files no longer match it.
    (Orbax's own async saves run their post-finalization callback before that rename, so the
    digest could not be written there: hence the thread.)
    """

    def __init__(self, directory: str, max_to_keep: int | None = 2, read_only: bool = False):
        """`read_only`: a reader, which neither creates the folder nor removes the half-written saves
        a killed run left; only the run's writer does (orbax removes them in the background, and two
        managers doing so at once raced on the same files)."""
        ocp = _orbax()
        options = ocp.CheckpointManagerOptions(
            max_to_keep=None if read_only else max_to_keep, enable_async_checkpointing=False,
            cleanup_tmp_directories=not read_only, read_only=read_only, create=not read_only,
        )
        self._writer = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="checkpoint")
        self._pending: concurrent.futures.Future | None = None
        self._manager = ocp.CheckpointManager(os.path.abspath(directory), options=options)

    def save(self, epoch: int, state: Any, meta: dict, params: Any = None) -> None:
        """Start saving `state` and `meta` at `epoch`, and `params` as an item of its own (what a
        loaded model reads: no optimiser state); the files are written in the background."""
        ocp = _orbax()
        host = lambda tree: jax.tree.map(lambda x: np.array(x, copy=True), tree)  # the device buffers are donated next
        items = {"state": ocp.args.StandardSave(host(state)), "meta": ocp.args.JsonSave(meta)}
        if params is not None:
            items["params"] = ocp.args.StandardSave(host(params))
        self.wait()
        self._pending = self._writer.submit(self._write, epoch, items)

    def _write(self, epoch: int, items: dict) -> None:
        with jax.profiler.TraceAnnotation("checkpoint:write"):  # seen by tcblran_bench.loop_profile
            self._manager.save(epoch, args=_orbax().args.Composite(**items), force=True)
            self._manager.wait_until_finished()
            step = self._step_dir(epoch)
            write_atomic(os.path.join(step, DIGEST), folder_digest(step))

    def wait(self) -> None:
        """Block until the save in flight is on disk with its digest; raise what it raised (a full
        disk or a file-size limit as a `WriteFailed`)."""
        pending, self._pending = self._pending, None
        if pending is not None:
            try:
                pending.result()
            except Exception as err:
                failure = _orbax_storage_failure(err, str(self._manager.directory))
                if failure is None:
                    raise
                raise failure from None

    def _step_dir(self, epoch: int) -> str:
        return os.path.join(str(self._manager.directory), str(epoch))

    def verify(self, epoch: int) -> None:
        """Raise `ValueError` if the files of checkpoint `epoch` do not match their recorded digest.

        A checkpoint without a digest was killed after orbax had finished it (complete, by orbax's
        rename) and before its digest was written: it is used, unverified, with a warning.
        """
        self.wait()
        step = self._step_dir(epoch)
        try:
            with open(os.path.join(step, DIGEST)) as f:
                recorded = f.read().strip()
        except FileNotFoundError:
            logging.getLogger("tcblran_jax").warning("checkpoint %d has no digest (its save was interrupted "
                                                     "after orbax finished it): restoring it unverified", epoch)
            return
        if folder_digest(step) != recorded:
            raise ValueError("its files do not match their digest (corrupted)")

    def meta(self, epoch: int) -> dict:
        """The metadata saved with checkpoint `epoch` (not verified)."""
        self.wait()
        args = _orbax().args
        return dict(self._manager.restore(epoch, args=args.Composite(meta=args.JsonRestore()))["meta"])

    def latest_epoch(self) -> int | None:
        self.wait()
        return self._manager.latest_step()

    def all_epochs(self) -> list[int]:
        self.wait()
        return list(self._manager.all_steps())

    def restore(self, epoch: int, like: Any) -> tuple[Any, dict]:
        """Restore the verified state saved at `epoch` into the structure (and dtypes) of `like`."""
        self.verify(epoch)
        args = _orbax().args
        out = self._manager.restore(
            epoch, args=args.Composite(state=args.StandardRestore(_abstract(like)), meta=args.JsonRestore()))
        return _cast_like(like, out["state"]), dict(out["meta"])

    def restore_params(self, epoch: int, like: Any) -> Any:
        """Restore only the verified `params` item saved at `epoch`, in the structure of `like`."""
        self.verify(epoch)
        args = _orbax().args
        out = self._manager.restore(epoch, args=args.Composite(params=args.StandardRestore(_abstract(like))))
        return _cast_like(like, out["params"])

    def set_aside(self, epoch: int) -> str:
        """Move an unreadable checkpoint out of the manager's folder (kept for inspection)."""
        self.wait()
        src = os.path.join(self._manager.directory, str(epoch))
        dst = os.path.join(os.path.dirname(str(self._manager.directory)), UNREADABLE, str(epoch))
        os.makedirs(os.path.dirname(dst), exist_ok=True)
        shutil.rmtree(dst, ignore_errors=True)
        shutil.move(src, dst)
        self._manager.reload()
        return dst

    def close(self) -> None:
        """Wait for the save in flight, then release the manager."""
        self.wait()
        self._writer.shutdown()
        self._manager.close()
