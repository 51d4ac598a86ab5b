"""Entry points. Importing this package, before JAX starts:

- gives XLA one host device per core (unless XLA_FLAGS already says otherwise), so the seed axis
  can be sharded across the cores;
- turns on JAX's persistent compilation cache in `$XDG_CACHE_HOME/tcblran_jax/xla` (default
  `~/.cache/...`) unless `JAX_COMPILATION_CACHE_DIR` is set (set it empty to switch it off), so a
  resumed run, a rerun or another grid cell of the same shape skips the XLA compile; every
  executable is cached, however quick its compile (`JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS`,
  JAX's default 1 s, left out the simulator and the many small programs of a run's start);
- makes Python's full garbage collections rarer and skips the last one at exit (`_quick_collector`).
"""

import atexit as _atexit
import gc as _gc
import os as _os
import time as _time

STARTED = _time.perf_counter()  # the process's start of work: timing.json's startup_s counts from here
STARTED_AT = _time.time()  # the same moment on the wall clock: what this process made is newer

from tcblran_studies.machine import usable_cores  # noqa: E402


def _quick_collector() -> None:
    """Full (generation 2) collections after 100 generation-1 ones instead of Python's 10, and none
    at exit. Tracing and compiling make millions of short-lived objects: a cold default run spent
    0.66 s in the collector, 0.47 s of it in full passes over every live object, against 0.18 s with
    this threshold; and the interpreter's last full pass at exit took 0.4 s more. The exit's
    `gc.freeze` is registered as this package is imported, so it runs after every exit handler
    registered later (a logger's flush), and leaves the objects alive at exit to the process's end
    (Python does not promise their `__del__` at exit either). Young collections are unchanged."""
    threshold0, threshold1, _ = _gc.get_threshold()
    _gc.set_threshold(threshold0, threshold1, 100)
    _atexit.register(_gc.freeze)


_quick_collector()


def _conf_dir() -> str:
    """The one config tree: an installed wheel carries the top-level `conf/` as `experiments/conf`
    (pyproject's package-dir); a clone reads `conf/` beside `experiments/`."""
    here = _os.path.dirname(_os.path.abspath(__file__))
    installed, clone = _os.path.join(here, "conf"), _os.path.join(_os.path.dirname(here), "conf")
    return installed if _os.path.isfile(_os.path.join(installed, "config.yaml")) else clone


CONF_DIR = _conf_dir()  # the Hydra configs of experiments.run and experiments.reproduce
TOOLS_DIR = _os.path.join(CONF_DIR, "tools")  # the other commands' configs

if "xla_force_host_platform_device_count" not in _os.environ.get("XLA_FLAGS", ""):
    _count = max(1, min(usable_cores(), 8))
    _os.environ["XLA_FLAGS"] = (
        _os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={_count}"
    ).strip()

if "JAX_COMPILATION_CACHE_DIR" not in _os.environ:
    _cache = _os.environ.get("XDG_CACHE_HOME") or _os.path.join(_os.path.expanduser("~"), ".cache")
    _os.environ["JAX_COMPILATION_CACHE_DIR"] = _os.path.join(_cache, "tcblran_jax", "xla")
_os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

from omegaconf import OmegaConf as _OmegaConf  # noqa: E402

from tcblran_jax.cli import usage as _usage  # noqa: E402  (after the flags: JAX reads them when it starts)

_OmegaConf.register_new_resolver("tcblran_usage", _usage, replace=True)  # --help's header (conf/tools/tool.yaml)
