"""The same train step in PyTorch, run in another Python (the `[bench]` extra), read back as JSON."""

from __future__ import annotations

import json
import os
import subprocess

from tcblran_bench.settings import Setting
from tcblran_jax.config import ConfigError


def torch_step(python: str, setting: Setting, seeds: int) -> dict:
    """`tcblran_bench/torch_step.py` (PyTorch, seeds batched with bmm) in the Python `python`, on
    the shapes and optimiser settings of `setting`: its JSON, with 1 and `seeds` seeds."""
    cfg, spec = setting.step_cfg, setting.step_cfg.spec
    flags = {"obs-dim": spec.obs_dim, "hidden": spec.hidden, "depth": spec.depth, "latent-dim": spec.latent_dim,
             "input-dim": spec.input_dim, "batch": cfg.batch_size, "horizon": cfg.weights.horizon, "lr": cfg.lr,
             "weight-decay": cfg.weight_decay, "grad-clip": cfg.grad_clip, "gamma-tc": cfg.weights.gamma_tc}
    script = os.path.join(os.path.dirname(__file__), "torch_step.py")
    return torch_reference(python, script, f"--seeds=1,{seeds}", *(f"--{k}={v}" for k, v in flags.items()))


def torch_reference(python: str, script: str, *args: str) -> dict:
    """A PyTorch script of the step run in the Python `python` with `args` (its JSON on stdout).

    Isolated (`-I`): the script's folder is not on its path, so no module beside it shadows one
    that torch imports. A failure is one line naming the script and its last line of stderr."""
    proc = subprocess.run([python, "-I", script, *args], capture_output=True, text=True)
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or [f"exit status {proc.returncode}"])[-1]
        raise ConfigError(f"{script} failed in {python}: {last}")
    return json.loads(proc.stdout)
