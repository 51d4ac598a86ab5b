"""`experiments.run -m`'s Hydra callback: after a sweep, one table of its jobs (the folder, what it
ran, whether it finished, its headline error), printed where the sweep was launched."""

from __future__ import annotations

import json
import os

from hydra.experimental.callback import Callback

from tcblran_studies.tables import markdown_table


def job_rows(sweep_dir: str) -> list[list]:
    """One row per job folder of `sweep_dir`: its name, system/noise/model, and its test (or
    validation) error's median, or that it did not finish."""
    rows = []
    for name in sorted(os.listdir(sweep_dir)) if os.path.isdir(sweep_dir) else []:
        folder = os.path.join(sweep_dir, name)
        if not os.path.isdir(folder):
            continue
        try:
            with open(os.path.join(folder, "results.json")) as f:
                r = json.load(f)
        except (OSError, ValueError):
            rows.append([name, "-", "not finished (no results.json)", None])
            continue
        c, ev = r.get("config", {}), r.get("evaluation")
        what = "/".join(str(c.get(k, {}).get("name", "?")) for k in ("system", "noise", "model"))
        median = (ev.get("headline", ev["summary"])["median"] if ev else None)
        rows.append([name, what, "finished" if ev else "finished (no evaluation)", median])
    return rows


class JobTable(Callback):
    """After a multirun of `experiments.run`, print the table of its jobs (any launcher: it reads
    their folders)."""

    def on_multirun_end(self, config, **kwargs) -> None:
        rows = job_rows(config.hydra.sweep.dir)
        print(f"\n{len(rows)} jobs in {config.hydra.sweep.dir}:\n")
        print(markdown_table(["job", "system/noise/model", "status", "error median"], rows))
