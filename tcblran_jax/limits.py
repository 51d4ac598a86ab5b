"""Sizes checked before anything is built: closed-form byte counts of what a run, a loaded model or
an MPC loop is about to allocate, against the machine's memory, and caps on what no user means.

Every estimate counts only arrays that must exist at once (float32 weights and AdamW moments,
float64 data), never building them, so it is a lower bound: what it refuses cannot fit, and what it
lets through may still not. The budget is the machine's physical memory (`memory_budget`). The
caps lie far above every real use (the paper: hidden 128-192, depth 2, latent 12, 10 seeds, 2200
samples, MPC horizon 20); beyond them a network or a loop only hangs its compiler or its solver.
"""

from __future__ import annotations

import math
import os
from typing import Callable, NamedTuple

MEMORY_ENV = "TCBLRAN_MEMORY_BYTES"  # a smaller (or larger) budget, in bytes, than physical memory
MAX_DEPTH = 64  # hidden layers per encoder / decoder: tracing a deeper net takes minutes
MAX_LATENT_DIM = 4096  # latent states: A is N_l x N_l per seed, and the init takes its SVD
MAX_SAMPLES = 10**7  # simulated samples per trajectory (system.num_samples, data.eval_steps)
MAX_HORIZON = 1000  # MPC steps: each solve is a dense QP in horizon x inputs unknowns

FLOAT32, FLOAT64 = 4, 8


class Part(NamedTuple):
    """One block of memory: what it is (naming the fields it grows with), its bytes, how to shrink it."""

    what: str
    nbytes: int
    advice: str


def physical_memory() -> int | None:
    """The machine's physical memory in bytes (`os.sysconf` pages times page size); None where the
    platform does not say."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return None


def memory_budget(error: Callable[[str], Exception]) -> tuple[int | None, str]:
    """The bytes a process may plan for and where that number comes from: `TCBLRAN_MEMORY_BYTES`
    if set (a number of bytes such as `8000000000` or `8e9`, else `error`), else the physical
    memory (None: no check)."""
    value = os.environ.get(MEMORY_ENV)
    if value is None:
        return physical_memory(), f"the physical memory; {MEMORY_ENV} sets another"
    try:
        budget = float(value)  # 8e9 too
    except ValueError:
        budget = 0.0
    if not (math.isfinite(budget) and budget >= 1):
        raise error(f"{MEMORY_ENV}={value!r} must be a positive number of bytes (or unset: the physical memory)")
    return int(budget), f"{MEMORY_ENV}={value}"


def size_text(nbytes: float) -> str:
    """`nbytes` in binary units, three significant digits: `1.5 GiB`."""
    for unit in ("bytes", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if nbytes < 1024 or unit == "PiB":
            return f"{nbytes:.3g} {unit}"
        nbytes /= 1024


def check_memory(parts: list[Part], subject: str, error: Callable[[str], Exception]) -> None:
    """Refuse (`error`, one line) `parts` whose total exceeds the budget, naming the largest part."""
    budget, source = memory_budget(error)
    total = sum(p.nbytes for p in parts)
    if budget is None or total <= budget:
        return
    big = max(parts, key=lambda p: p.nbytes)
    raise error(f"{subject} needs at least {size_text(total)} of memory, over the budget of {size_text(budget)} "
                f"({source}): {big.what} alone takes {size_text(big.nbytes)}; {big.advice}")


def check_cap(name: str, value: int, cap: int, what: str, error: Callable[[str], Exception]) -> None:
    """Refuse (`error`, one line) `value` of the field `name` above `cap`."""
    if value > cap:
        raise error(f"{name}={value} exceeds the limit of {cap} {what} (tcblran_jax.limits; docs/usage.md, Limits)")


# ---------------------------------------------------------------- the estimates


def mlp_params(in_dim: int, hidden: int, depth: int, out_dim: int) -> int:
    """Weights and biases of `model.MLP`: `in -> hidden x depth -> out`."""
    if depth == 0:
        return (in_dim + 1) * out_dim
    return (in_dim + 1) * hidden + (depth - 1) * (hidden + 1) * hidden + (hidden + 1) * out_dim


def model_params(obs_dim: int, input_dim: int, latent_dim: int, hidden: int, depth: int) -> int:
    """One seed's parameters: encoder, decoder, `A (N_l, N_l)` and `B (m, N_l, N_l)`."""
    nets = mlp_params(obs_dim, hidden, depth, latent_dim) + mlp_params(latent_dim, hidden, depth, obs_dim)
    return nets + (1 + input_dim) * latent_dim**2


def training_state_bytes(params: int, seeds: int, averaged: bool) -> int:
    """Float32 parameters, gradients and AdamW's two moments per seed (and the moving average)."""
    return FLOAT32 * params * seeds * (5 if averaged else 4)


def activation_bytes(seeds: int, batch: int, k_m: int, horizon: int, hidden: int, depth: int, latent: int) -> int:
    """What one vmapped training step keeps for its gradient: the encoder's hidden layers at each
    window's start, the latent rollout over `horizon` steps, the decoder's at the `k_m + 1` decoded ones."""
    return FLOAT32 * seeds * batch * ((k_m + 2) * depth * hidden + (horizon + 1) * latent)


def series_bytes(samples: int, obs_dim: int, input_dim: int) -> int:
    """The training trajectories of `samples` samples: float64 as read, their float32 `windows.Series`
    and its two int32 indices per window (the windows are gathered from it in the step, never stored)."""
    return samples * ((obs_dim + input_dim) * (FLOAT64 + FLOAT32) + 2 * 4)


def simulation_bytes(num_samples: int, state_dim: int, input_dim: int, lift_dim: int) -> int:
    """A simulated trajectory: float64 states and inputs, its lift, the noise and the noisy lift."""
    return FLOAT64 * num_samples * (state_dim + input_dim + 3 * lift_dim)


def evaluation_bytes(seeds: int, trajectories: int, steps: int, obs_dim: int, latent: int, hidden: int) -> int:
    """An evaluation set of float64 observations and every seed's prediction of it: the float32
    rollout (one hidden layer, the latents, the output) and its float64 unscaled copy."""
    samples = trajectories * steps
    return FLOAT64 * samples * obs_dim + seeds * samples * (FLOAT32 * (hidden + latent + obs_dim) + FLOAT64 * obs_dim)


def loaded_model_bytes(params: int, seeds: int) -> int:
    """A model being loaded: the float32 zeros that give the checkpoint its shapes and the arrays read."""
    return 2 * FLOAT32 * params * seeds


def mpc_loop_bytes(loops: int, horizon: int, input_dim: int, state_dim: int, steps: int) -> int:
    """`loops` closed loops at once (vmapped): each QP's Jacobian `(H (d + 2m), H m)`, Gauss-Newton
    matrix and box constraints `(3 H m, H m)`, in float64; and the states and inputs they return."""
    unknowns = horizon * input_dim
    residuals = horizon * (state_dim + 2 * input_dim)
    per_loop = FLOAT64 * (unknowns * residuals + 3 * unknowns**2 + (steps + 1) * (state_dim + input_dim + 1))
    return loops * per_loop

