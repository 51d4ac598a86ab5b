"""Taking a run folder: what a run may write there, what `run.overwrite=true` may remove, and the
manifest that records what the project's runs wrote.

`manifest.json` lists the entries (files and folders) the project's runs wrote into the folder; a
run records its own before it writes them. A run refuses a folder where an entry it would write
exists and no run wrote it; `run.overwrite=true` removes only what the manifest lists, in a folder
holding nothing else. A folder from before the manifest is a run's when its results or its
checkpoints verify as the project's. Every check comes before the first removal.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from typing import Callable

from tcblran_jax import atomic
from tcblran_jax import checkpoint as ckpt_lib
from tcblran_jax.config import ConfigError
from tcblran_jax.folder import BOOKKEEPING, MANIFEST
from tcblran_jax.loading import RESULTS


@dataclasses.dataclass(frozen=True)
class Takeover:
    """What taking a checked folder does: remove an earlier run's entries, record this run's."""

    out_dir: str
    remove: tuple[str, ...]
    record: tuple[str, ...]

    def apply(self) -> None:
        """Remove `remove`, then list `record` in the manifest: the folder is this run's."""
        if self.remove:  # a removal killed half-way leaves what is left listed
            self._write_manifest(self.remove + self.record)
        for name in self.remove:
            path = os.path.join(self.out_dir, name)
            if os.path.isdir(path) and not os.path.islink(path):
                shutil.rmtree(path)
            else:
                os.unlink(path)
        self._write_manifest(self.record)

    def _write_manifest(self, names: tuple[str, ...]) -> None:
        atomic.write_json_atomic(os.path.join(self.out_dir, MANIFEST), {"written": sorted(set(names))})


@dataclasses.dataclass(frozen=True)
class Claim:
    """What a run asks of its folder: the entries it writes, how the project's earlier runs there are
    recognised, and whether it replaces one (`overwrite`)."""

    out_dir: str
    writes: tuple[str, ...]  # the entries this run writes into the folder
    may_write: tuple[str, ...]  # every entry a run writes: a folder's own where it predates the manifest
    is_this_run: Callable[[dict], bool]  # a results record: is it this config's run?
    is_project_record: Callable[[dict], bool]  # a results record: did this project write it?
    overwrite: bool = False

    def check(self) -> Takeover:
        """Refuse, writing nothing, a folder this run may not take; what taking it then does.

        `overwrite` removes the project's entries, in a folder holding nothing else; otherwise an
        entry this run writes must be absent or the project's, and a finished run there must be this
        config's (a rerun of the same config only re-evaluates it).
        """
        _check_bookkeeping(self.out_dir)
        ours = self.project_entries()
        if self.overwrite:
            return Takeover(self.out_dir, _removable(self.out_dir, ours), self.writes)
        _check_no_clash(self.out_dir, self.writes, ours)
        self._check_finished(ours)
        kept = tuple(name for name in ours if not name.startswith(atomic.TEMPORARY))
        return Takeover(self.out_dir, (), kept + self.writes)

    def project_entries(self) -> set[str]:
        """The folder's entries that the project's runs wrote: those its manifest lists or, in a folder
        from before the manifest whose results or checkpoints verify, those a run writes; and the
        temporary files of their atomic writes. A symbolic link is never one."""
        listed = read_manifest(self.out_dir)
        if listed is None:
            listed = self.may_write if _verified(self.out_dir, self.is_project_record) else ()
        present = os.listdir(self.out_dir)
        names = set(listed) | {n for n in present if n.startswith(atomic.TEMPORARY) and n.endswith(tuple(listed))}
        return {n for n in names if n in present and not os.path.islink(os.path.join(self.out_dir, n))}

    def _check_finished(self, ours: set[str]) -> None:
        path = os.path.join(self.out_dir, RESULTS)
        if RESULTS not in ours:
            return
        try:
            with open(path) as f:
                same = self.is_this_run(json.load(f))
        except (OSError, ValueError, KeyError, TypeError):
            raise ConfigError(f"{path} is unreadable; pass run.overwrite=true to replace the run") from None
        if not same:
            raise ConfigError(f"{self.out_dir} holds a finished run of another config; pass run.overwrite=true to "
                              "replace it")


def read_manifest(out_dir: str) -> tuple[str, ...] | None:
    """The entries `out_dir`'s manifest lists; None without one. A manifest that is not one (not a
    list of plain names) is a `ConfigError`."""
    path = os.path.join(out_dir, MANIFEST)
    if not os.path.lexists(path):
        return None
    try:
        with open(path) as f:
            written = json.load(f)["written"]
        if isinstance(written, list) and all(isinstance(name, str) and _plain(name) for name in written):
            return tuple(written)
    except (OSError, ValueError, KeyError, TypeError):
        pass
    raise ConfigError(f"{path} is not a run's manifest (a list of the entries it wrote); move it away or choose "
                      "another folder")


def _plain(name: str) -> bool:
    """Whether `name` is one entry of a folder: no path, not `.` or `..`."""
    return name not in ("", ".", "..") and "/" not in name and "\\" not in name


def _verified(out_dir: str, is_project_record) -> bool:
    """Whether a folder without a manifest is a project run's: its results are a record the project
    wrote, or one of its checkpoints matches its digest."""
    results = os.path.join(out_dir, RESULTS)
    if not os.path.islink(results) and is_project_record(atomic.read_json(results)):
        return True
    folder = os.path.join(out_dir, ckpt_lib.CHECKPOINTS)
    if os.path.islink(folder) or not os.path.isdir(folder):
        return False
    steps = sorted((name for name in os.listdir(folder) if name.isdigit()), key=int, reverse=True)
    return any(_matches_digest(os.path.join(folder, step)) for step in steps)


def _matches_digest(step: str) -> bool:
    try:
        with open(os.path.join(step, ckpt_lib.DIGEST)) as f:
            recorded = f.read().strip()
        return not os.path.islink(step) and ckpt_lib.folder_digest(step) == recorded
    except OSError:
        return False


def _check_bookkeeping(out_dir: str) -> None:
    """Refuse a lock, owner record or manifest that is not a plain file: the run would follow it."""
    for name in BOOKKEEPING:
        path = os.path.join(out_dir, name)
        if os.path.lexists(path) and (os.path.islink(path) or not os.path.isfile(path)):
            raise ConfigError(f"{out_dir} holds {_listing(out_dir, [name])}, which no run of this project wrote; "
                              "remove it or choose another folder")


def _check_no_clash(out_dir: str, writes: tuple[str, ...], ours: set[str]) -> None:
    """Refuse a folder where an entry this run writes exists and no run of the project wrote it."""
    clash = sorted(name for name in writes if os.path.lexists(os.path.join(out_dir, name)) and name not in ours)
    if clash:
        raise ConfigError(f"{out_dir} holds {_listing(out_dir, clash)}, which no run of this project wrote and "
                          "this run would write; move it away or choose another folder")


def _removable(out_dir: str, ours: set[str]) -> tuple[str, ...]:
    """What `run.overwrite=true` removes: the project's entries, in a folder holding nothing else,
    each of which can be removed whole (all checked before anything is removed)."""
    foreign = sorted(set(os.listdir(out_dir)) - ours - set(BOOKKEEPING))
    if foreign:
        raise ConfigError(f"run.overwrite=true: {out_dir} holds {_listing(out_dir, foreign)}, which no run of this "
                          "project wrote; move it away (or choose another folder) to replace the run")
    for path in (os.path.join(out_dir, name) for name in sorted(ours)):
        if os.path.isdir(path):
            _check_removable(path)
    return tuple(sorted(ours))


def _check_removable(folder: str) -> None:
    """Refuse a folder this process cannot empty (links in it are removed, never followed)."""
    for root, _, _ in os.walk(folder, onerror=_cannot_remove):
        if not os.access(root, os.R_OK | os.W_OK | os.X_OK):
            raise ConfigError(f"run.overwrite=true cannot empty {root} (no permission); nothing was removed")


def _cannot_remove(err: OSError) -> None:
    raise ConfigError(f"run.overwrite=true cannot read {err.filename} ({err.strerror}); nothing was removed")


def _listing(out_dir: str, names: list[str]) -> str:
    """`a, b/ and c (a symbolic link)`: entries of `out_dir` as a user reads them (the first five)."""
    shown = [_entry(os.path.join(out_dir, name)) for name in names[:5]]
    if len(names) > 5:
        shown.append(f"{len(names) - 5} more")
    return shown[0] if len(shown) == 1 else ", ".join(shown[:-1]) + " and " + shown[-1]


def _entry(path: str) -> str:
    name = os.path.basename(path)
    if os.path.islink(path):
        return f"{name} (a symbolic link)"
    return name + "/" if os.path.isdir(path) else name
