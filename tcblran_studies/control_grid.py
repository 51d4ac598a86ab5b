"""The control grid: every trained run of a reproduction folder on every task, and one table.

Layout: `OUT/<regime>/runs/<run>` (trained by `experiments.reproduce`), `OUT/<regime>/control/
<run>_<task>/` (one study each, skipped when its `control.json` exists: the grid resumes; with
`control.choose=true`, `<run>_<task>_chosen/`), and
`OUT/control_summary.json` / `.md`. With `pick`, each cell also gets the controller `picked`: of the
named variants' chosen controllers, the one whose choice's own validation loops scored lower (a
choice between trained model classes by closed-loop validation, docs/control_learning.md §3).
"""

from __future__ import annotations

import dataclasses
import glob
import json
import math
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor, as_completed

import numpy as np

from tcblran_jax import atomic
from tcblran_jax.config import ConfigError
from tcblran_jax.loading import read_results
from tcblran_studies import control as study_lib
from tcblran_studies import control_report
from tcblran_studies.control_choice import CHOSEN
from tcblran_studies.grid import MODELS, NOISES, SYSTEMS
from tcblran_studies.machine import cpu_model
from tcblran_studies.tables import fmt, markdown_table

REGIMES = ("paper", "control_data")  # `control_data` is conf/experiment/control_data.yaml
TASKS = ("track", "regulate")
DATA_SECTIONS = ("system", "noise", "data")  # the recorded config's sections that make the training data
ANCHORS = ("oracle", "edmdc", "bilinear_edmd")  # the upper bound and the classical MPCs, before the learned ones
PICKED = "picked"  # the controller `pick` picks per cell among chosen controllers


def run_configs(out: str, regime: str) -> dict[str, dict]:
    """`{run_dir: recorded config}` of every finished run of `regime`."""
    return {os.path.dirname(path): read_results(os.path.dirname(path))["config"]
            for path in sorted(glob.glob(os.path.join(out, regime, "runs", "*", "results.json")))}


def run_names(cfg: dict) -> set[str]:
    """The names a run answers to in `study=`: its controller (`model.name`) and its variant
    (`experiment`), where its recorded config has them."""
    model = cfg.get("model")
    names = (model.get("name") if isinstance(model, dict) else None, cfg.get("experiment"))
    return {name for name in names if isinstance(name, str)}


def run_dirs(out: str, regime: str, systems, noises, names=()) -> list[str]:
    """The finished runs of `regime` for the given systems and noise levels (and, where `names` is
    not empty, only those that answer to one of them: `run_names`)."""
    return [run_dir for run_dir, cfg in run_configs(out, regime).items()
            if cfg["system"]["name"] in systems and cfg["noise"]["name"] in noises
            and (not names or run_names(cfg) & set(names))]


def study_dir(out: str, regime: str, run_dir: str, task: str, chosen: bool = False) -> str:
    """A study's folder; a study with the closed-loop choice (`control.choose`) has its own, beside
    the run's plain study."""
    return os.path.join(out, regime, "control", f"{os.path.basename(run_dir)}_{task}{CHOSEN if chosen else ''}")


def setting_dir(out: str, regime: str, run_dir: str, setting: study_lib.Setting) -> str:
    """The folder of `run_dir`'s study on `setting`."""
    return study_dir(out, regime, run_dir, str(setting.task), chosen=setting.choice is not None)


def setting_record(setting: study_lib.Setting) -> dict:
    """What a study's `control.json` says of its setting, in its JSON form: what a reused study must match."""
    choice = None if setting.choice is None else {"blend": list(setting.choice.blend), "ics": setting.choice.ics}
    return json.loads(json.dumps(study_lib.setting_fields(setting) | {"choice": choice}))


def recorded_setting(study: dict) -> dict:
    """`setting_record`'s fields as a finished study recorded them (without `asked` where a study
    made before the sizes were recorded has none)."""
    choice = study.get("choice")
    asked = {"asked": study["asked"]} if "asked" in study else {}
    return {"task": study["task"], "mpc": study["mpc"], "snr_db": study.get("snr_db"),
            "split": study.get("split", "test"), **asked,
            "choice": None if choice is None else {"blend": choice["blend"], "ics": choice["ics"]}}


def check_existing(out: str, regime: str, task: str, run_dirs_: list[str], make_setting) -> None:
    """Refuse, before anything runs, a finished study the grid would reuse that was made with other
    control settings than these (the grid resumes by folder name; it would mix settings silently)."""
    for run_dir in run_dirs_:
        setting = make_setting(task, float(read_results(run_dir)["config"]["system"]["u_max"]))
        path = os.path.join(setting_dir(out, regime, run_dir, setting), control_report.RESULTS)
        if not os.path.isfile(path):
            continue
        with open(path) as f:
            got = recorded_setting(json.load(f))
        want = setting_record(setting)
        if "asked" not in got:  # its sizes (initial states, steps, seeds) cannot be compared
            del want["asked"]
        differ = _first_difference(got, want)
        if differ is not None:
            key, was, asked = differ
            raise ConfigError(f"{path} was made with {key}={was}, this command asks {asked}: give another out= (a "
                              f"finished study is reused, not made again)")


def _first_difference(got, want, prefix: str = ""):
    """`(dotted key, recorded value, asked value)` of the first field that differs, or None."""
    if isinstance(got, dict) and isinstance(want, dict):
        for key in want:
            found = _first_difference(got.get(key), want[key], f"{prefix}{key}.")
            if found is not None:
                return found
        return None
    return None if got == want else (prefix.rstrip("."), got, want)


def run_studies(out: str, regime: str, tasks, run_dirs_: list[str], make_setting, log=print, jobs: int = 1) -> None:
    """Study each run on each of `tasks` that has no finished study, `jobs` studies at once (each in
    its own process; 1: all in this one, where runs of one shape share compiled loops); each study
    is written as it finishes."""
    todo = pending_studies(out, regime, tasks, run_dirs_, make_setting)
    if jobs == 1 or len(todo) <= 1:
        for job in todo:
            log(study_into(*job))
        return
    # fresh ("spawn") processes that inherit this one's environment (XLA's flags, the compilation
    # cache). Not joblib's loky: it sets OPENBLAS_NUM_THREADS=1 in its workers, where NumPy's fits
    # round differently (a grid's numbers moved, docs/control_learning.md §4), and it restarts a
    # worker whose memory grows by 300 MB, as a study's compiled loops do
    with ProcessPoolExecutor(min(jobs, len(todo)), mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(study_into, *job) for job in todo]
        try:
            for future in as_completed(futures):
                log(future.result())
        except BaseException:
            pool.shutdown(cancel_futures=True)  # the studies written so far stay
            raise


def pending_studies(out: str, regime: str, tasks, run_dirs_: list[str], make_setting) -> list[tuple]:
    """`(regime, run_dir, setting, target)` of each study still to make. The oracle and the classical
    peers depend only on the training data, so they run in the first study of each group of runs
    trained on the same data, not in every one, and not at all where a finished study of the group
    ran them (`anchored_data`), whether this command studies that run or not. A finished study is
    reused where its settings are these (`check_existing`)."""
    todo = []
    every_run = run_configs(out, regime)
    configs = {run_dir: every_run.get(run_dir) or read_results(run_dir)["config"] for run_dir in run_dirs_}
    for task in tasks:
        check_existing(out, regime, task, run_dirs_, make_setting)
        anchored = anchored_data(out, regime, task, every_run | configs, make_setting)
        for run_dir, cfg in configs.items():
            data = data_key(cfg)
            setting = dataclasses.replace(make_setting(task, float(cfg["system"]["u_max"])), anchors=data not in anchored)
            anchored.add(data)
            target = setting_dir(out, regime, run_dir, setting)
            if not os.path.isfile(os.path.join(target, control_report.RESULTS)):
                todo.append((regime, run_dir, setting, target))
    return todo


def data_key(cfg: dict) -> str:
    """What a run's recorded config says of its training data (`DATA_SECTIONS`), as one string."""
    return json.dumps([cfg[k] for k in DATA_SECTIONS], sort_keys=True)


def anchored_data(out: str, regime: str, task: str, configs: dict[str, dict], make_setting) -> set[str]:
    """The training data (`data_key`) whose oracle and classical peers a finished study of these runs
    (`{run_dir: recorded config}`) already ran on `task` with this command's settings, the choice
    aside (they do not depend on it): a plain study serves the chosen ones, and the other way round.
    Only studies that recorded the sizes they were asked for count, so that their initial states and
    steps are this command's."""
    done = set()
    for run_dir, cfg in configs.items():
        want = _without_choice(setting_record(make_setting(task, float(cfg["system"]["u_max"]))))
        for chosen in (False, True):
            path = os.path.join(study_dir(out, regime, run_dir, task, chosen), control_report.RESULTS)
            study = atomic.read_json(path)  # {} where there is no finished study
            if study.get("anchors") and "asked" in study and _without_choice(recorded_setting(study)) == want:
                done.add(data_key(cfg))
    return done


def _without_choice(record: dict) -> dict:
    return {k: v for k, v in record.items() if k != "choice"}


def study_into(regime: str, run_dir: str, setting: study_lib.Setting, target: str) -> str:
    """`run_dir`'s study on `setting`, written into `target`; its log line."""
    results, trajectories, reference = study_lib.study(run_dir, setting)
    results["regime"] = regime
    control_report.write_study(target, results, trajectories, reference)
    return f"{regime} {os.path.basename(run_dir)} {setting.task}: {results['wall_s']:.0f} s"


def summary(out: str) -> dict:
    """Every study under `out`, as rows `(regime, system, noise, task) -> controller -> scores`
    (the anchors, the same for each run of a setting, from the study that ran them)."""
    rows = {}
    for path in sorted(glob.glob(os.path.join(out, "*", "control", "*", control_report.RESULTS))):
        with open(path) as f:
            r = json.load(f)
        run = r["run"]
        key = "/".join([r.get("regime", run["experiment"] or "paper"), run["system"], run["noise"], r["task"]])
        row = rows.setdefault(key, {"mpc": r["mpc"], "num_ics": r["num_ics"], "steps": r["steps"], "methods": {},
                                    "studies_wall_s": 0.0})
        row["studies_wall_s"] += r["wall_s"]
        for name, m in r["methods"].items():
            row["methods"].setdefault(name, {k: m[k] for k in ("error", "relative_to_none", "bound_violations")}
                                      | {k: m[k] for k in ("solve_ms", "members") if k in m})
            if name.endswith(CHOSEN) and r.get("choice"):
                row.setdefault("choice_scores", {})[name] = choice_score(r["choice"])
    return rows


def choice_score(record: dict) -> float:
    """A chosen controller's score on its choice's own validation states: the median over its seeds
    of each seed's chosen candidate's median error relative to no control (inf where undefined)."""
    best = [min(math.inf if e is None else e for e in row) for row in record["validation_relative_to_none"]]
    return float(np.median(best))


def pick(rows: dict, variants) -> dict:
    """`rows` with, in each cell, `picked`: the chosen controller of `variants` (conf/experiment
    names, in order of precedence on ties) whose choice scored lower on its validation states.
    Only validation numbers decide; a cell without any of them gets none."""
    for row in rows.values():
        scores = row.get("choice_scores", {})
        found = [name for name in (f"{v}{CHOSEN}" for v in variants) if name in scores]  # scored: in the row
        if found:
            best = min(found, key=scores.get)  # the first of equal scores
            row["methods"][PICKED] = row["methods"][best] | {"picked": best}
    return rows


def _order(key: str):
    regime, system, noise, task = key.split("/")
    index = lambda options, v: options.index(v) if v in options else len(options)  # noqa: E731
    return index(REGIMES, regime), index(TASKS, task), index(SYSTEMS, system), index(NOISES, noise)


def controllers(rows: dict) -> list[str]:
    """The table's columns: the anchors, then every learned controller found (the paper's models in
    their order, the others by name)."""
    found = {name for row in rows.values() for name in row["methods"]} - {"none", *ANCHORS}
    known = [m for name in MODELS for m in (name, f"{name}_median", f"{name}_mean") if m in found]
    return [*ANCHORS, *known, *sorted(found - set(known))]


def summary_table(rows: dict) -> str:
    """Median error relative to no control per setting and controller (1: no better than nothing)."""
    columns = controllers(rows)
    header = ["regime", "task", "system", "noise", "no-control error", *columns]
    lines = []
    for key in sorted(rows, key=_order):
        regime, system, noise, task = key.split("/")
        methods = rows[key]["methods"]
        cells = [methods[c]["relative_to_none"]["median"] if c in methods else None for c in columns]
        lines.append([regime, task, system, noise, methods["none"]["error"]["median"], *cells])
    return markdown_table(header, lines)


def write_summary(out: str, command: str, wall_s: float | None, variants=()) -> tuple[dict, str]:
    """`out/control_summary.{json,md}` of every study under `out` (with `picked` among `variants`'
    chosen controllers, where given); the summary and its Markdown."""
    rows = pick(summary(out), variants)
    studies_s = sum(r["studies_wall_s"] for r in rows.values())
    doc = {"command": command, "wall_s": wall_s, "studies_wall_s": studies_s, "machine": cpu_model(), "settings": rows}
    atomic.write_json_atomic(os.path.join(out, "control_summary.json"), doc)
    violations = sum(m["bound_violations"] for r in rows.values() for m in r["methods"].values())
    text = (f"# Control grid\n\n`{command}`\n\nMedian over initial states (and model seeds) of the closed-loop error "
            f"relative to no control (1 = no better than doing nothing, 0 = perfect). This command: {fmt(wall_s)} s; "
            f"the studies it found: {fmt(studies_s)} s, on {cpu_model()}; input-bound violations in all loops: {violations}.\n\n{summary_table(rows)}\n")
    atomic.write_atomic(os.path.join(out, "control_summary.md"), text)
    return doc, text
