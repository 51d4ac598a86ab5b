"""Benchmark the MPC: `python -m experiments.benchmark_control run_dir=RUN [table_runs=[RUN,...]] [json=PATH]`.

On `run_dir`: one compiled solve (median, p95 ms), closed-loop throughput and quality, per solver,
task and controller. On `table_runs` (the runs of one setting, e.g. its BLRAN, tcBLRAN and
tcblran_plus runs): the wall time of its full control table per task (see `tcblran_bench.control`).
"""

import experiments  # noqa: F401  (host devices, before JAX starts)

import dataclasses
from typing import Optional

import hydra
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, OmegaConf

from tcblran_bench import control as bench
from tcblran_jax import atomic
from tcblran_jax.cli import ToolRun, one_line_config_errors, refuse_bad_input
from tcblran_jax.config import ConfigError


@dataclasses.dataclass
class BenchmarkControlConfig:
    run_dir: Optional[str] = MISSING  # a finished run's folder (null: no solver rows)
    table_runs: list[str] = dataclasses.field(default_factory=list)  # one setting's runs: time its full table
    json: Optional[str] = None  # where to write the results (default: print only)
    steps: int = 60  # control steps of each closed loop
    solves: int = 200  # timed single solves per controller
    seeds: int = 3  # model seeds controlled one by one
    run: ToolRun = dataclasses.field(default_factory=ToolRun)  # run.debug=true: tracebacks


ConfigStore.instance().store(name="benchmark_control_schema", node=BenchmarkControlConfig)


@one_line_config_errors
@hydra.main(config_path=experiments.TOOLS_DIR, config_name="benchmark_control", version_base="1.3")
@refuse_bad_input
def main(cfg) -> None:
    if OmegaConf.is_missing(cfg, "run_dir"):
        raise ConfigError("missing argument run_dir=... (run_dir=null with table_runs=[...] times only the tables)")
    results = bench.results(cfg.run_dir, list(cfg.table_runs), steps=cfg.steps, solves=cfg.solves, seeds=cfg.seeds)
    if cfg.json:
        atomic.write_json_atomic(cfg.json, results)
    print(bench.table(results))


if __name__ == "__main__":
    main()
