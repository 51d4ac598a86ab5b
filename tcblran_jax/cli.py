"""Shared command-line behaviour: bad input is one readable line and a non-zero exit."""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
import shlex
import signal
import sys
import threading

from tcblran_jax import failures
from tcblran_jax.config import ConfigError, one_line
from tcblran_jax.data import DataError

EXIT_BAD_INPUT = 2
# What bad input raises: our own errors, and the file system's refusals (a read-only run folder,
# a path that is a file where a folder is needed, or the other way round).
BAD_INPUT = (ConfigError, DataError, PermissionError, IsADirectoryError, NotADirectoryError, FileExistsError)


def check_choices(values, allowed: dict, may_be_empty=()) -> None:
    """Refuse, in one line, a list option (`values[name]`, None: its default) that names a choice
    outside `allowed[name]`, or none at all unless `name` is in `may_be_empty`."""
    for name, choices in allowed.items():
        value = values[name]
        if value is not None and ([v for v in value if v not in choices] or not (value or name in may_be_empty)):
            raise ConfigError(f"{name}={list(value)}: expected one or more of {list(choices)}")


def check_counts(values, names, prefix: str = "", null_means: str = "") -> None:
    """Refuse, in one line, a count option `values.NAME` below 1 (None is its default: allowed)."""
    for name in names:
        value = getattr(values, name)
        if value is not None and value < 1:
            null = f" (or null: {null_means})" if null_means else ""
            raise ConfigError(f"{prefix}{name}={value} must be >= 1{null}")


def invocation(module: str) -> str:
    """This process's command line as `python -m MODULE ARGS`, shell-quoted: what a study records."""
    return shlex.join(["python", "-m", module, *sys.argv[1:]])


def usage(job_name: str) -> str:
    """`--help`'s header for the command `experiments.JOB_NAME`: its console script and module, then
    its own docstring (what it does and its arguments)."""
    import importlib.metadata

    module = f"experiments.{job_name}"
    scripts = [e.name for e in importlib.metadata.entry_points(group="console_scripts")
               if e.value.split(":")[0] == module]
    main = sys.modules.get("__main__")
    if module not in sys.modules and getattr(getattr(main, "__spec__", None), "name", None) == module:
        sys.modules[module] = main  # python -m runs the command as __main__; a console script imports it
    doc = getattr(sys.modules.get(module), "__doc__", None) or ""
    names = f"{scripts[0]} (python -m {module})" if scripts else f"python -m {module}"
    return f"{names} [key=value ...]\n\n{doc.strip()}\n\nEvery key is in the config below, with its default.\n"


@dataclasses.dataclass
class ToolRun:
    """A tool's process options, spelt as experiments.run's (whose `debug` is a config group):
    `run.debug=true` shows a traceback instead of a one-line error."""

    debug: bool = False


def _debugging() -> bool:
    return bool(os.environ.get("TCBLRAN_DEBUG")) or "run.debug=true" in sys.argv


LAUNCHER_EXTRAS = {"submitit": "slurm", "ray": "ray"}  # a launcher plugin's config -> the extra that installs it


def hydra_error_line(err: BaseException) -> str:
    """A Hydra or OmegaConf error (a bad override, a value of the wrong type, an unknown group
    option) on one line: its message, then the first line of what caused it; a launcher whose
    plugin is not installed says which extra installs it."""
    message = str(err).split("Config search path:")[0]  # where Hydra looked: noise to a user
    cause = err.__cause__
    detail = str(cause).strip().splitlines()[0] if cause is not None and str(cause).strip() else ""
    line = one_line(message) + (f": {detail}" if detail else "")
    if line.startswith("Config group override must be"):  # `debug=true`: `debug` is a group of experiments.run
        line += " (a config group takes one of its options, as +debug=small; tracebacks: run.debug=true)"
    for plugin, extra in LAUNCHER_EXTRAS.items():
        if f"hydra/launcher/{plugin}" in line:
            return f"{line} (this launcher's plugin is not installed: pip install 'tcblran-jax[{extra}]')"
    return line


def one_line_config_errors(main):
    """Hydra's own refusals of the command line as one line `error: ...` and exit status 2, like
    `refuse_bad_input`, instead of Hydra's several lines and exit status 1.

    Hydra reports these inside `hydra.main` and offers no hook for the format, so this wrapper turns
    its reporting off (`HYDRA_FULL_ERROR=1`: it raises instead) and reports them itself.
    """
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    @functools.wraps(main)
    def wrapper(*args, **kwargs):
        os.environ["HYDRA_FULL_ERROR"] = "1"
        try:
            return main(*args, **kwargs)
        except (HydraException, OmegaConfBaseException, ValueError) as err:
            if _debugging() or not (isinstance(err, (HydraException, OmegaConfBaseException)) or _from_hydra(err)):
                raise
            print(f"error: {hydra_error_line(err)}", file=sys.stderr, flush=True)
            sys.exit(EXIT_BAD_INPUT)

    return wrapper


def _from_hydra(err: BaseException) -> bool:
    """Whether Hydra itself raised `err` (its defaults list raises a bare ValueError for a config
    group given a boolean, `debug=true`), not the command it runs."""
    tb = err.__traceback__
    while tb is not None and tb.tb_next is not None:
        tb = tb.tb_next
    return tb is not None and tb.tb_frame.f_globals.get("__name__", "").startswith("hydra.")


def refuse_bad_input(fn):
    """Turn bad input (`BAD_INPUT`) into one line `error: ...` on stderr and exit status 2, and a
    run that could not finish (`failures`: divergence, a full disk, SIGINT or SIGTERM) into one
    line and its own exit status (1; 130 and 143 for the signals).

    Set `TCBLRAN_DEBUG=1` (or pass `run.debug=true`) to see the traceback instead.
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        previous = signal.getsignal(signal.SIGTERM)
        failures.stop_on_sigterm()
        try:
            return fn(*args, **kwargs)
        except KeyboardInterrupt:
            _exit_one_line(failures.Stopped(signal.SIGINT, failures.UNFINISHED))
        except BAD_INPUT as err:
            _exit_one_line(err, EXIT_BAD_INPUT)
        except (failures.RunFailed, failures.WriteFailed, failures.Stopped) as err:
            _exit_one_line(err, err.exit_status)
        finally:
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGTERM, previous)

    return wrapper


def _exit_one_line(err: BaseException, status: int | None = None) -> None:
    """Print `err` as one line `error: ...` and exit with `status` (default `err.exit_status`);
    under debugging, raise it instead."""
    if _debugging():
        raise err
    logging.getLogger("tcblran_jax").debug("stopped", exc_info=True)
    print(f"error: {one_line(err)}", file=sys.stderr, flush=True)
    sys.exit(err.exit_status if status is None else status)
