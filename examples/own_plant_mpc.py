# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # MPC on your own plant with the step controller
#
# Your plant is a function `x_next = f(x, u)` over one control interval (a simulator, or the
# interface to real hardware). Record episodes of it, train a model on them, and control the plant
# with `tj.Controller`, step by step, beside EDMDc's MPC fitted on the same episodes.
# (Open this file as a notebook with jupytext, or run it as a script.)

# %%
import os

import numpy as np

import tcblran_jax as tj
from tcblran_jax import config, control, peers, run

QUICK = os.environ.get("TCBLRAN_EXAMPLES_QUICK") == "1"  # the test suite's tiny configuration
dt = 0.1


def plant(x, u):
    """A pendulum with friction and a saturating motor: x = [angle, rate], one interval of dt."""
    for _ in range(20):
        a = -9.8 * np.sin(x[0]) - 0.2 * x[1] + 2.0 * np.tanh(u[0])
        x = x + (dt / 20) * np.array([x[1], a])
    return x


# %% [markdown]
# ## 1. Record episodes under random inputs, and train on them
#
# The model sees the plant's states directly here (`y = x`), so the states are the measurement:
# `state_basis` is the identity.

# %%
rng = np.random.default_rng(1)
ys, us = [], []
for _ in range(6):
    x, u = rng.uniform([-1, -1], [1, 1]), rng.uniform(-1, 1, (199, 1))
    xs = [x]
    for u_k in u:
        xs.append(plant(xs[-1], u_k))
    ys.append(np.stack(xs))
    us.append(u)
np.savez("plant_episodes.npz", y=np.stack(ys), u=np.stack(us), dt=dt)
cfg = config.to_config({
    "system": {"name": "from_file", "n_train": None},
    "data": {"path": "plant_episodes.npz", "split": "validation", "eval_steps": 100},
    "model": {"hidden": 16 if QUICK else 64, "latent_dim": 8},
    "train": {"seeds": 1 if QUICK else 5, "epochs": 5 if QUICK else 200},
    "peers": ["edmdc"],
})
run.train_and_evaluate(cfg, "runs/plant")
model = tj.load_run("runs/plant")

# %% [markdown]
# ## 2. The step controller
#
# `ctrl.step(y, reference)` returns the input to apply now; it keeps the last input and the
# shifted plan between calls, and compiles once. The reference is the states wanted at the next
# steps (here: swing to 1 rad and hold).

# %%
basis = np.eye(2)
mpc = tj.MPC(horizon=20, u_max=1.0)
learned = tj.Controller(mpc, control.learned_predictor(model, basis, "median"))
target = np.array([1.0, 0.0])
x = np.zeros(2)
for k in range(10 if QUICK else 60):
    u = learned.step(x, target)  # y = x: the measurement is the state
    x = plant(x, u)
print("learned model's MPC: angle", x[0], "after", learned.steps, "steps")

# %% [markdown]
# ## 3. Closed loops of your plant function, against EDMDc's MPC on the same episodes

# %%
edmdc = peers.fit_edmdc(ys[0], us[0], extra=tuple(zip(ys[1:-1], us[1:-1])))
reference = np.repeat(target[None, None], 11 if QUICK else 61, axis=1)  # (N=1, K+1, d)
x0 = np.zeros((1, 2))
for name, predictor in (("learned", control.learned_predictor(model, basis, "median")),
                        ("edmdc", control.peer_predictor(edmdc, basis))):
    loop = tj.closed_loop(mpc, predictor, plant, x0, reference)  # a plain function plant
    error, _ = control.task_errors("regulate", loop.x, reference)
    print(f"{name:8s} mean distance to the target {float(error[0]):.3f}, |u| <= {np.abs(loop.u).max():.2f}")
