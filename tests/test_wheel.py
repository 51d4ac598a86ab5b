"""Installable anywhere: the built wheel, installed in a fresh virtual environment outside the
repository, trains a short run with its console script, predicts from it, and runs a one-cell grid."""

import os
import subprocess
import sys

import numpy as np
import pytest

from tests.helpers import REPO

pytestmark = pytest.mark.slow


def _run(args, **kwargs):
    proc = subprocess.run(args, capture_output=True, text=True, **kwargs)
    assert proc.returncode == 0, (args, proc.stdout[-2000:], proc.stderr[-3000:])
    return proc


def test_the_wheel_installs_and_runs_outside_the_repository(tmp_path):
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-w", str(tmp_path / "dist"), REPO])
    (wheel,) = (tmp_path / "dist").glob("tcblran_jax-*.whl")
    _run([sys.executable, "-m", "venv", str(tmp_path / "venv")])
    bin_dir = tmp_path / "venv" / "bin"
    _run([str(bin_dir / "pip"), "install", "--quiet", str(wheel)])
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "XLA_FLAGS")}
    _run([str(bin_dir / "tcblran-run"), "+debug=small", "train.epochs=10", "hydra.run.dir=run"], cwd=work, env=env)
    assert (work / "run" / "results.json").exists() and (work / "run" / "error_vs_time.png").exists()
    np.savez(work / "in.npz", y0=np.zeros((2, 64)), u=np.zeros((2, 5, 1)))
    _run([str(bin_dir / "tcblran-predict"), "run_dir=run", "input=in.npz", "output=out.npz"], cwd=work, env=env)
    assert np.load(work / "out.npz")["y"].shape == (2, 2, 6, 64)
    _run([str(bin_dir / "tcblran-reproduce"), "system=pendulum", "noise=clean", "model=blran", "+debug=small",
          "train.epochs=10", "hydra.sweep.dir=grid/runs"], cwd=work, env=env)  # the grid's config and callback ship
    assert (work / "grid" / "runs" / "pendulum_clean_blran" / "results.json").exists()
    assert "| pendulum/clean |" in (work / "grid" / "summary.md").read_text()
    imported = _run([str(bin_dir / "python"), "-c", "import tcblran_jax, experiments; print(tcblran_jax.__file__)"],
                    cwd=work, env=env).stdout
    assert str(tmp_path / "venv") in imported
