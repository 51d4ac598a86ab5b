"""Shared command-line behaviour: bad input is one readable line and a non-zero exit."""

from __future__ import annotations

import functools
import logging
import os
import sys

from tcblran_jax.config import ConfigError
from tcblran_jax.data import DataError

EXIT_BAD_INPUT = 2


def refuse_bad_input(fn):
    """Turn `ConfigError`/`DataError` into `error: ...` on stderr and exit status 2.

    Set `TCBLRAN_DEBUG=1` (or pass `run.debug=true`) to see the traceback instead.
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (ConfigError, DataError) as err:
            if os.environ.get("TCBLRAN_DEBUG") or "run.debug=true" in sys.argv:
                raise
            logging.getLogger("tcblran_jax").debug("bad input", exc_info=True)
            print(f"error: {err}", file=sys.stderr, flush=True)
            sys.exit(EXIT_BAD_INPUT)

    return wrapper
