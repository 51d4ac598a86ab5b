# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Your own data: train, predict, export, and a NumPy rollout
#
# A file of episodes of a system you know nothing about goes in; a model that predicts it comes
# out, as a run folder, an `.npz` any NumPy program reads, and a prediction rolled forward in plain
# NumPy from that export. (Open this file as a notebook with jupytext, or run it as a script.)

# %%
import os

import numpy as np

import tcblran_jax as tj
from tcblran_jax import config, run

QUICK = os.environ.get("TCBLRAN_EXAMPLES_QUICK") == "1"  # the test suite's tiny configuration

# %% [markdown]
# ## 1. The data: episodes `y (E, T, n)` under inputs `u (E, T-1, m)`, sampled every `dt`
#
# Here they come from a damped two-mass system with a nonlinear spring, measured through 6
# channels; yours come from your experiment. The last episode is held out for validation
# (`data.split=validation`); the file could also carry a test set (`test_y0`, `test_u`, `test_y`).

# %%
rng = np.random.default_rng(0)
dt, episodes, length = 0.05, 4, 400
mixing = rng.normal(size=(4, 6))


def step(x, u):  # four states, two inputs, integrated with small Euler steps
    for _ in range(10):
        q, v = x[:2], x[2:]
        a = -np.array([2.0, 1.0]) * q - 0.3 * v - 0.5 * q**3 + np.array([[1.0, 0.0], [0.5, 1.0]]) @ u
        x = x + (dt / 10) * np.concatenate([v, a])
    return x


ys, us = [], []
for e in range(episodes):
    x, u = rng.uniform(-1, 1, 4), rng.uniform(-1, 1, (length - 1, 2))
    states = [x]
    for k in range(length - 1):
        states.append(step(states[-1], u[k]))
    ys.append(np.stack(states) @ mixing + 0.01 * rng.normal(size=(length, 6)))
    us.append(u)
np.savez("episodes.npz", y=np.stack(ys), u=np.stack(us), dt=dt)

# %% [markdown]
# ## 2. Train: 10 seeds of tcBLRAN in one program

# %%
cfg = config.to_config({
    "system": {"name": "from_file", "n_train": None},
    "data": {"path": "episodes.npz", "split": "validation", "eval_steps": 100},
    "model": {"hidden": 16 if QUICK else 64, "latent_dim": 8},
    "train": {"seeds": 2 if QUICK else 10, "epochs": 10 if QUICK else 300, "batch_size": 32},
    "peers": ["dmdc", "edmdc"],
})
results = run.train_and_evaluate(cfg, "runs/own_data")
print("validation error (seed median):", results["evaluation"]["ensemble"]["median"]["summary"]["median"])
print("EDMDc on the same data:        ", results["peers"]["edmdc"]["summary"]["median"])

# %% [markdown]
# ## 3. Predict with the run's model, in data units

# %%
model = tj.load_run("runs/own_data")
y0, u = ys[-1][0], us[-1][:100]
prediction = model.predict(y0, u, ensemble="median")  # (101, 6)
print("prediction error over 100 steps:", np.linalg.norm(prediction - ys[-1][:101]) / np.linalg.norm(ys[-1][:101]))

# %% [markdown]
# ## 4. Export, and roll the export forward in NumPy alone
#
# The `.npz` holds every weight under its path (seed axis first), `A`, `B`, the scaler and a JSON
# `spec` that says how to run them: nothing of this package is needed to use it.

# %%
tj.export_npz(model, "model.npz")
with np.load("model.npz") as f:
    w = {k: f[k] for k in f.files}

seed = int(np.flatnonzero(~w["diverged"])[0])
low, span = w["scaler_low"], w["scaler_span"]


def mlp(prefix, x, layers):
    for i in range(layers):
        x = x @ w[f"{prefix}/dense{i}/kernel"][seed] + w[f"{prefix}/dense{i}/bias"][seed]
        if i < layers - 1:
            x = np.tanh(x)
    return x


layers = cfg.model.depth + 1
z = mlp("encoder", 2 * (y0 - low) / span - 1, layers)
outputs = [z]
for u_k in u:  # z+ = (A + sum_i u_i B_i) z
    z = (w["A"][seed] + np.einsum("m,mij->ij", u_k, w["B"][seed])) @ z
    outputs.append(z)
numpy_prediction = (mlp("decoder", np.stack(outputs), layers) + 1) * span / 2 + low
print("NumPy rollout against predict:", np.abs(numpy_prediction - model.predict(y0, u)[seed]).max())
assert np.allclose(numpy_prediction, model.predict(y0, u)[seed], atol=1e-3 * np.abs(numpy_prediction).max())
