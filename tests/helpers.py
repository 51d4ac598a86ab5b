"""Shared helpers for the tests that drive the command-line entry points."""

import os
import subprocess
import sys

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A small, fast configuration of the real pipeline (pendulum, 2 seeds, narrow networks): conf/debug/small.yaml.
SMALL = ["+debug=small"]


def cli(module: str, *args: str, timeout: float = 300, **popen) -> subprocess.CompletedProcess:
    """Run `python -m module args...` from the repository root."""
    env = dict(os.environ, PYTHONPATH=REPO)
    env.pop("TCBLRAN_DEBUG", None)
    return subprocess.run([sys.executable, "-m", module, *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=timeout, **popen)


def popen(module: str, *args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=REPO)
    return subprocess.Popen([sys.executable, "-m", module, *args], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
