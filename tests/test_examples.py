"""The tutorials of examples/ run as written, in their tiny configuration, each in an empty folder."""

import os
import pathlib
import subprocess
import sys

import pytest

from tests.helpers import REPO

EXAMPLES = sorted((pathlib.Path(REPO) / "examples").glob("*.py"))


def test_there_are_the_three_tutorials():
    assert {p.stem for p in EXAMPLES} == {"own_data", "own_plant_mpc", "sweep_vs_peers"}


SLOW = {"sweep_vs_peers"}  # its sweep and peers are covered by tests/test_sweeps.py and tests/test_peers.py


@pytest.mark.parametrize("path", [pytest.param(p, marks=pytest.mark.slow) if p.stem in SLOW else p for p in EXAMPLES],
                         ids=lambda p: p.stem)
def test_a_tutorial_runs_in_an_empty_folder(path, tmp_path):
    env = dict(os.environ, PYTHONPATH=REPO, TCBLRAN_EXAMPLES_QUICK="1")
    env.pop("TCBLRAN_DEBUG", None)
    proc = subprocess.run([sys.executable, str(path)], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert path.read_text().startswith("# ---\n# jupyter:\n#   jupytext:")  # opens as a notebook (percent format)
