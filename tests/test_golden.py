"""A golden run: a short pendulum training whose loss and errors are pinned to stored numbers.

The numbers were produced by the code before the redesign and reproduced bit for bit after it; a
refactor that changes any of them changes the method's numbers. (Pinned to float32 CPU results,
with a tolerance for another CPU's vector units.)
"""

import json

import pytest

from tcblran_jax import config as config_lib
from tcblran_jax import run as run_lib

GOLDEN_OVERRIDES = {"train": {"seeds": 2, "epochs": 60}, "model": {"hidden": 16}, "peers": ["dmdc"],
                    "run": {"log_every": 30, "checkpoint_every": 30}}
FINAL_LOSS = [0.011858578771352768, 0.04367629438638687]  # per seed, epoch 59
TEST_ERROR = {"mean": 0.5447033844285758, "median": 0.4452250599466093, "min": 0.3158989661722544,
              "max": 1.0246868550272101}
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
