"""A golden run: a short pendulum training whose loss and errors are pinned to stored numbers.

The numbers were produced by the code before the redesign and reproduced bit for bit after it; a
refactor that changes any of them changes the method's numbers. (Pinned to float32 CPU results,
with a tolerance for another CPU's vector units; one device and vmapped seeds, since a seed's
float32 sums depend on how its seeds are batched: see docs/method.md §13.)
"""

import json

import pytest

from tcblran_jax import config as config_lib
from tcblran_jax import run as run_lib

GOLDEN_OVERRIDES = {"train": {"seeds": 2, "epochs": 60}, "model": {"hidden": 16}, "peers": ["dmdc"],
                    "run": {"log_every": 30, "checkpoint_every": 30, "checkpoint_min_s": 0, "devices": 1, "batching": "vmap"}}
FINAL_LOSS = [0.011754958890378475, 0.043704282492399216]  # per seed, epoch 59
TEST_ERROR = {"mean": 0.5469892525128033, "median": 0.4474556227448584, "min": 0.32023284382562167,
              "max": 1.0272229297221083}
DMDC_ERROR = {"mean": 0.2698505305155524, "median": 0.26560954484344546}


def test_golden_pendulum_run(tmp_path):
    results = run_lib.train_and_evaluate(config_lib.to_config(GOLDEN_OVERRIDES), str(tmp_path))
    last = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()][-1]
    assert last["epoch"] == 59
    assert last["loss"] == pytest.approx(FINAL_LOSS, rel=1e-4)
    summary = results["evaluation"]["summary"]
    for key, value in TEST_ERROR.items():
        assert summary[key] == pytest.approx(value, rel=1e-4), key
    for key, value in DMDC_ERROR.items():  # float64 numpy: exact up to BLAS summation order
        assert results["peers"]["dmdc"]["summary"][key] == pytest.approx(value, rel=1e-9), key
