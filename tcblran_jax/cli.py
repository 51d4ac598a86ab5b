"""Shared command-line behaviour: bad input is one readable line and a non-zero exit."""

from __future__ import annotations

import functools
import logging
import os
import sys

from tcblran_jax.config import ConfigError
from tcblran_jax.data import DataError

EXIT_BAD_INPUT = 2
# What bad input raises: our own errors, and the file system's refusals (a read-only run folder,
# a path that is a file where a folder is needed, or the other way round).
BAD_INPUT = (ConfigError, DataError, PermissionError, IsADirectoryError, NotADirectoryError, FileExistsError)


def one_line(err: BaseException) -> str:
    """An error's message on one line (omegaconf's span several)."""
    return "; ".join(line.strip() for line in str(err).splitlines() if line.strip())


def refuse_bad_input(fn):
    """Turn bad input (`BAD_INPUT`) into one line `error: ...` on stderr and exit status 2.

    Set `TCBLRAN_DEBUG=1` (or pass `run.debug=true`) to see the traceback instead.
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except BAD_INPUT as err:
            if os.environ.get("TCBLRAN_DEBUG") or {"run.debug=true", "debug=true"} & set(sys.argv):
                raise
            logging.getLogger("tcblran_jax").debug("bad input", exc_info=True)
            print(f"error: {one_line(err)}", file=sys.stderr, flush=True)
            sys.exit(EXIT_BAD_INPUT)

    return wrapper
