"""A golden run: a short pendulum training whose loss and errors are pinned to stored numbers.

The numbers were produced by the code before the redesign and reproduced bit for bit after it; a
refactor that changes any of them changes the method's numbers. They are float32 CPU results, and
XLA's CPU kernels sum in another order where the processor has 512-bit vector units: after 60
epochs the two orders differ by about 0.3 %, far beyond any rounding tolerance. So each
instruction set has its own pinned numbers, each produced by the same code (one device and
vmapped seeds, since a seed's float32 sums also depend on how its seeds are batched: see
docs/method.md §13).
"""

import dataclasses
import json

import pytest

from tcblran_jax import config as config_lib
from tcblran_jax import run as run_lib
from tcblran_jax import chunks as chunks_lib

GOLDEN_OVERRIDES = {"train": {"seeds": 2, "epochs": 60}, "model": {"hidden": 16}, "peers": ["dmdc"],
                    "run": {"log_every": 30, "checkpoint_every": 30, "checkpoint_min_s": 0, "devices": 1, "batching": "vmap"}}
PINNED = {  # instruction set -> (final loss per seed at epoch 59, test error summary)
    "avx512": ([0.011754958890378475, 0.043704282492399216],  # 2-core Intel Xeon
               {"mean": 0.5469892525128033, "median": 0.4474556227448584, "min": 0.32023284382562167,
                "max": 1.0272229297221083}),
    "avx2": ([0.011767886579036713, 0.04356437548995018],  # 2-core AMD EPYC
             {"mean": 0.5424811146394146, "median": 0.4432325646615215, "min": 0.31987759085531325,
              "max": 1.0172795970160966}),
}
DMDC_ERROR = {"mean": 0.2698505305155524, "median": 0.26560954484344546}


def instruction_set() -> str:
    """`avx512` where the CPU has AVX-512 (foundation), else `avx2`."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
    except OSError:
        flags = []
    return "avx512" if "avx512f" in flags else "avx2"


def test_golden_pendulum_run(tmp_path):
    final_loss, test_error = PINNED[instruction_set()]
    results = run_lib.train_and_evaluate(config_lib.to_config(GOLDEN_OVERRIDES), str(tmp_path))
    last = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()][-1]
    assert last["epoch"] == 59
    assert last["loss"] == pytest.approx(final_loss, rel=1e-4)
    summary = results["evaluation"]["summary"]
    for key, value in test_error.items():
        assert summary[key] == pytest.approx(value, rel=1e-4), key
    for key, value in DMDC_ERROR.items():  # float64 numpy: exact up to BLAS summation order
        assert results["peers"]["dmdc"]["summary"][key] == pytest.approx(value, rel=1e-9), key


def test_the_chunk_compiled_before_the_data_serves_the_run_and_changes_no_number(tmp_path, monkeypatch):
    """A simulated run compiles its first chunk from its config while its data are made
    (`run.compile_before_data`); the trainer takes that program only where its own first chunk has
    the same signature. A run that took it and one whose program's signature was made not to match
    (so it compiled its own after the data) give the same metrics and scores."""
    overrides = GOLDEN_OVERRIDES | {"train": {"seeds": 2, "epochs": 10},
                                    "run": GOLDEN_OVERRIDES["run"] | {"log_every": 5, "checkpoint_every": 5}}
    adopted, adopt, before_data = [], chunks_lib._adopt, run_lib.compile_before_data
    monkeypatch.setattr(chunks_lib, "_adopt", lambda chunks, ahead, n: (adopted.append(n), adopt(chunks, ahead, n)))
    took = run_lib.train_and_evaluate(config_lib.to_config(overrides), str(tmp_path / "took"))
    assert adopted == [5]
    monkeypatch.setattr(run_lib, "compile_before_data",
                        lambda cfg, pool: dataclasses.replace(before_data(cfg, pool), signature=("another",)))
    own = run_lib.train_and_evaluate(config_lib.to_config(overrides), str(tmp_path / "own"))
    assert adopted == [5], "a program compiled for another signature served the run"
    assert took["evaluation"]["summary"] == own["evaluation"]["summary"]
    assert (tmp_path / "took" / "metrics.jsonl").read_text() == (tmp_path / "own" / "metrics.jsonl").read_text()
