"""Cluster sweeps on a real engine: Hydra's submitit launcher with its local executor (the SLURM
launcher's machinery), a 2-job sweep, one job preempted mid-training, requeued and resumed."""

import json
import os
import subprocess
import sys
import time

import pytest

from tests.helpers import REPO, SMALL

pytestmark = pytest.mark.slow

SWEEP = ["-m", *SMALL, "train.epochs=3000", "run.log_every=100", "run.checkpoint_every=100", "run.resume=true",
         "hydra/launcher=local", "train.seed=0,1"]


def _task_pids() -> list[int]:
    """PIDs of submitit's job processes (`python -u -m submitit.core._submit`)."""
    out = subprocess.run(["ps", "-eo", "pid,args"], capture_output=True, text=True).stdout
    return [int(line.split()[0]) for line in out.splitlines() if "submitit.core._submit" in line]


def test_a_preempted_local_submitit_job_is_requeued_and_resumes(tmp_path):
    from submitit.local.local import LocalJobEnvironment

    sweep_dir = tmp_path / "sweep"
    env = dict(os.environ, PYTHONPATH=REPO)
    proc = subprocess.Popen([sys.executable, "-m", "experiments.run", *SWEEP, f"hydra.sweep.dir={sweep_dir}"],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    first = sweep_dir / "0_pendulum_clean_tcblran"
    deadline = time.time() + 240
    while not (first / "checkpoints" / "200").exists():  # job 0 has checkpoints: preempt it
        assert time.time() < deadline and proc.poll() is None, "job 0 never checkpointed"
        time.sleep(0.2)
    pids = _task_pids()
    assert pids, "no submitit job process found"
    os.kill(pids[0], LocalJobEnvironment._usr_sig())
    out, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, out[-3000:]
    for job in ("0", "1"):
        assert json.loads((sweep_dir / f"{job}_pendulum_clean_tcblran" / "results.json").read_text())["evaluation"]
    timings = [json.loads((sweep_dir / f"{j}_pendulum_clean_tcblran" / "timing.json").read_text()) for j in "01"]
    resumed = [t["resumed_at_epoch"] for t in timings if "resumed_at_epoch" in t]
    assert len(resumed) == 1 and 0 < resumed[0] < 3000, timings


def test_a_sweep_runs_through_the_ray_launcher_on_a_local_cluster(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_ray_launcher", reason="the [ray] extra is not installed")
    sweep_dir = tmp_path / "sweep"
    env = dict(os.environ, PYTHONPATH=REPO)
    out = subprocess.run([sys.executable, "-m", "experiments.run", "-m", *SMALL, "train.seed=0,1",
                          "hydra/launcher=ray_local", f"hydra.sweep.dir={sweep_dir}"],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, (out.stdout + out.stderr)[-3000:]
    for job in ("0", "1"):
        folder = sweep_dir / f"{job}_pendulum_clean_tcblran"
        assert json.loads((folder / "results.json").read_text())["config"]["train"]["seed"] == int(job)
        assert json.loads((folder / "timing.json").read_text())["devices"] == 1  # 2 jobs at once share 2 cores
