"""Atomic writes of files (a temporary file, fsync and a rename: never half-written; a full disk
is one line naming the file), and the JSON helpers of the result files."""

from __future__ import annotations

import errno
import json
import math
import os
import re
import socket
import tempfile
from typing import Any

from tcblran_jax.failures import WriteFailed

STORAGE_ERRORS = {errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EROFS, errno.EIO}  # the storage, not the input
WHAT_TO_DO = "free space (or raise the file-size or quota limit) and run again; a run resumes with run.resume=true"
TEMPORARY = ".tmp-"  # how the temporary files begin (they end with the file's name)
_WRITER = re.compile(re.escape(TEMPORARY) + r"(\d+)@([^-/]+)-")


def write_atomic(path: str, text: str) -> None:
    """Write `text` to `path` through a temporary file and a rename: never half-written."""
    write_bytes_atomic(path, text.encode())


def write_bytes_atomic(path: str, data: bytes) -> None:
    """Write `data` to `path` through a temporary file, fsync and a rename.

    The temporary file `.tmp-PID@HOST-...NAME` beside `path` names its writer, so a later write of
    the same file removes those whose writer died (`kill -9`) instead of leaving them behind. A
    full disk or a file-size limit is a `WriteFailed` naming the file.
    """
    directory = os.path.dirname(os.path.abspath(path))
    name = os.path.basename(path)
    try:
        os.makedirs(directory, exist_ok=True)
        remove_stale_temporaries(directory, name)
        fd, tmp = tempfile.mkstemp(dir=directory, prefix=f"{TEMPORARY}{os.getpid()}@{_host()}-", suffix=name)
    except OSError as err:
        raise storage_failure(err, path) from None
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates 0600; a result file gets the usual permissions
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(err, OSError):
            raise storage_failure(err, path) from None
        raise


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9.]", "_", socket.gethostname()) or "host"


def remove_stale_temporaries(directory: str, name: str) -> list[str]:
    """Remove the temporary files of `name` in `directory` left by a writer of this host that no
    longer runs; the paths removed."""
    removed = []
    for entry in os.listdir(directory):
        match = _WRITER.match(entry)
        if match and entry.endswith(name) and match[2] == _host() and not _alive(int(match[1])):
            try:
                os.unlink(os.path.join(directory, entry))
                removed.append(os.path.join(directory, entry))
            except FileNotFoundError:  # another writer cleaned it first
                pass
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def storage_failure(err: OSError, path: str) -> OSError:
    """A storage error as a `WriteFailed` naming `path`; any other `OSError` unchanged."""
    if err.errno in STORAGE_ERRORS:
        return WriteFailed(err.errno, f"cannot write {path}: {os.strerror(err.errno)}; {WHAT_TO_DO}")
    return err


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_json_atomic(path: str, obj: Any) -> None:
    write_atomic(path, json.dumps(obj, indent=1, allow_nan=False) + "\n")


def finite_json(obj: Any) -> Any:
    """`obj` with every non-finite float (an undefined score or mean) as None: strict JSON has no inf."""
    if isinstance(obj, dict):
        return {k: finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_json(v) for v in obj]
    return (float(obj) if math.isfinite(obj) else None) if isinstance(obj, float) else obj


def read_json(path: str) -> dict:
    """The JSON object in `path`, or `{}` when the file is missing or unreadable."""
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return {}
