# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # A sweep against the classical peers: the table and the figure
#
# `experiments.reproduce` is a Hydra multirun of `experiments.run`: every override with commas is a
# sweep axis. Each run fits the classical Koopman peers (DMDc, EDMDc, bilinear EDMD, with and
# without re-lifting, and persistence) on its own training data and scores them beside the
# learned seeds; the sweep ends with one table and the paper's figures. (Open this file as a
# notebook with jupytext, or run it as a script; in a notebook, `!python -m ...` does the same.)

# %%
import os
import subprocess
import sys

QUICK = os.environ.get("TCBLRAN_EXAMPLES_QUICK") == "1"  # the test suite's tiny configuration
size = ["+debug=small", "train.epochs=5", "data.num_eval=5"] if QUICK else []
sweep = ["system=pendulum", "noise=clean", "model=blran,tcblran"] if QUICK else \
        ["system=pendulum,duffing", "noise=clean,20db,10db", "model=blran,tcblran"]
subprocess.run([sys.executable, "-m", "experiments.reproduce", *sweep, *size, "hydra.sweep.dir=sweep/runs"],
               check=True)

# %% [markdown]
# ## The table
#
# `sweep/summary.md`: the time-averaged relative error (the paper's metric) over the test initial
# conditions and seeds, per setting, for each model and each peer.

# %%
with open("sweep/summary.md") as f:
    print(f.read())

# %% [markdown]
# ## The figure
#
# Box plots of the error of every seed and initial condition, the peers as markers:
# `sweep/figures/error_boxplots.png` (and `.pdf`).

# %%
if "ipykernel" in sys.modules:  # in a notebook; a script says where it is
    from IPython.display import Image, display

    display(Image("sweep/figures/error_boxplots.png"))
print("figure:", os.path.abspath("sweep/figures/error_boxplots.png"))
