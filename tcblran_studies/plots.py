"""Figures of the paper: error box plots (Figs. 2, 4, 5), error vs. time (Fig. 3) and trajectories.

Only numpy and matplotlib's object-oriented API (`matplotlib.figure.Figure`) are used, so no
pyplot state or global backend is touched. Every public plotting function writes
`path_stem + ".png"` and `path_stem + ".pdf"` (creating the parent folder) and returns those paths.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from tcblran_studies.grid import MODELS, NOISES

__all__ = [
    "finite_values", "dropped_counts", "error_boxplots_figure", "error_boxplots",
    "error_vs_time_figure", "error_vs_time", "trajectory_figure", "trajectory_plot", "save_figure",
]

_NOISE_LABELS = {"clean": "clean", "20db": "20 dB SNR"}
_MODEL_LABELS = {"blran": "BLRAN", "tcblran": "tcBLRAN"}
_MODEL_COLORS = {"blran": "C7", "tcblran": "C0"}
_OTHER_COLORS = ("C1", "C2", "C3", "C4", "C5", "C6", "C8", "C9")
_ERROR_LABEL = "time-averaged relative error"


def finite_values(a) -> tuple[np.ndarray, int]:
    """The finite entries of `a` flattened to float, and how many were dropped (inf, NaN, None)."""
    arr = np.asarray(a if a is not None else [], dtype=float).ravel()
    keep = np.isfinite(arr)
    return arr[keep], int(arr.size - keep.sum())


def _as_float(a) -> np.ndarray:
    """`a` as a float array with None and +-inf turned into NaN."""
    arr = np.array(a, dtype=float)
    arr[~np.isfinite(arr)] = np.nan
    return arr


def save_figure(fig: Figure, path_stem) -> list[Path]:
    """Write `fig` to `<path_stem>.png` and `<path_stem>.pdf`, creating the parent folder; the files
    hold no date, so the same figure is the same bytes."""
    stem = str(path_stem)
    Path(stem).parent.mkdir(parents=True, exist_ok=True)
    paths = [Path(stem + ".png"), Path(stem + ".pdf")]
    for path in paths:
        fig.savefig(path, dpi=150, metadata={"CreationDate": None} if path.suffix == ".pdf" else None)
    return paths


def _save_and_close(fig: Figure, path_stem) -> list[Path]:
    """Save `fig` (see `save_figure`), then release its artists."""
    try:
        return save_figure(fig, path_stem)
    finally:
        fig.clear()


def _model_color(name, i: int) -> str:
    """BLRAN gray and tcBLRAN blue in every figure (any letter case); the i-th other colour otherwise."""
    return _MODEL_COLORS.get(str(name).lower(), _OTHER_COLORS[i % len(_OTHER_COLORS)])


def _ordered(keys, preferred) -> list:
    """`keys` with those in `preferred` first (in that order), then the rest as given."""
    keys = list(keys)
    return [k for k in preferred if k in keys] + [k for k in keys if k not in preferred]


def dropped_counts(errors: Mapping) -> dict:
    """`{system: {noise: {model: n_dropped}}}`: non-finite values each box of `error_boxplots` drops."""
    return {
        system: {noise: {model: finite_values(vals)[1] for model, vals in by_model.items()}
                 for noise, by_model in by_noise.items()}
        for system, by_noise in errors.items()
    }


def _box_label(model, n_kept: int, n_dropped: int) -> str:
    """Tick label under a box: model name, sample count, and the non-finite count if any."""
    label = f"{_MODEL_LABELS.get(model, str(model))}\nn={n_kept}"
    return label + (f"\n{n_dropped} non-finite dropped" if n_dropped else "")


def _box_panel(ax, by_model: Mapping, peer_values: Mapping | None, peer_colors: dict) -> None:
    """Draw one (system, noise) panel: a box per model, n/dropped in the tick labels, peer lines."""
    models = _ordered(by_model, MODELS)
    positions = np.arange(1, len(models) + 1)
    labels, dropped, has_data = [], [], False
    for i, (pos, model) in enumerate(zip(positions, models)):
        vals, n_dropped = finite_values(by_model[model])
        if vals.size:
            has_data = True
            box = ax.boxplot([vals], positions=[pos], widths=0.6, patch_artist=True,
                             flierprops={"markersize": 3, "alpha": 0.6}, medianprops={"color": "k"})
            box["boxes"][0].set_facecolor(_model_color(model, i))
        labels.append(_box_label(model, vals.size, n_dropped))
        dropped.append(n_dropped)
    ax.set_xticks(positions, labels, fontsize=8)
    for tick, n_dropped in zip(ax.get_xticklabels(), dropped):
        tick.set_color("C3" if n_dropped else "k")
    ax.set_xlim(0.4, len(models) + 0.6)
    for name, value in (peer_values or {}).items():
        value = float(value) if value is not None else np.nan
        if np.isfinite(value) and value > 0:
            has_data = True
            color = peer_colors.setdefault(name, _OTHER_COLORS[(len(peer_colors) + 1) % len(_OTHER_COLORS)])
            ax.axhline(value, ls="--", lw=1.2, color=color)
    if not has_data:
        ax.text(0.5, 0.5, "no finite data", transform=ax.transAxes, ha="center", va="center")
        ax.set_ylim(1e-3, 1.0)
    ax.set_yscale("log")


def error_boxplots_figure(errors: Mapping, *, peers: Mapping | None = None, title: str | None = None) -> Figure:
    """The Figs. 2/4/5 figure: a row per system, a (clean, 20 dB) panel pair, a box per model."""
    systems = list(errors)
    if not systems:
        raise ValueError("errors is empty: nothing to plot")
    noises = _ordered({n for by_noise in errors.values() for n in by_noise}, NOISES)
    fig = Figure(figsize=(3.2 * len(noises), 2.6 * len(systems) + 0.6), layout="constrained")
    axes = np.atleast_2d(fig.subplots(len(systems), len(noises), sharey="row", squeeze=False))
    peer_colors: dict = {}
    for i, system in enumerate(systems):
        for j, noise in enumerate(noises):
            ax = axes[i, j]
            by_model = errors[system].get(noise, {})
            peer_values = ((peers or {}).get(system) or {}).get(noise)
            _box_panel(ax, by_model, peer_values, peer_colors)
            ax.set_title(f"{system}, {_NOISE_LABELS.get(noise, str(noise))}", fontsize=10)
            if j == 0:
                ax.set_ylabel(_ERROR_LABEL)
            ax.grid(True, axis="y", which="major", alpha=0.3)
    if peer_colors:
        handles = [Line2D([], [], ls="--", color=c, label=str(n)) for n, c in peer_colors.items()]
        fig.legend(handles=handles, loc="outside lower center", ncols=min(len(handles), 4), fontsize=8)
    if title:
        fig.suptitle(title)
    return fig


def error_boxplots(errors: Mapping, path_stem, *, peers: Mapping | None = None,
                   title: str | None = None) -> list[Path]:
    """Figs. 2, 4, 5: box plots of time-averaged relative errors; returns the written paths.

    `errors` is `{system: {noise: {model: errors}}}` (non-finite values are dropped and the count
    shown under each box, see `dropped_counts`); `peers` is `{system: {noise: {name: median}}}`,
    drawn as dashed reference lines.
    """
    return _save_and_close(error_boxplots_figure(errors, peers=peers, title=title), path_stem)


def error_vs_time_figure(curves: Mapping, dt: float, *, title: str | None = None) -> Figure:
    """The Fig. 3 figure: median relative error per label with a shaded 5-95 % band, log y."""
    if not curves:
        raise ValueError("curves is empty: nothing to plot")
    fig = Figure(figsize=(6.0, 3.6), layout="constrained")
    ax = fig.subplots()
    any_positive = False
    for i, (label, curve) in enumerate(curves.items()):
        median = _as_float(curve["median"]).ravel()
        t = np.arange(median.size) * float(dt)
        color = _model_color(label, i)
        ax.plot(t, np.where(median > 0, median, np.nan), color=color, label=str(label))
        any_positive |= bool(np.any(median > 0))
        if curve.get("q05") is not None and curve.get("q95") is not None:
            lo, hi = _as_float(curve["q05"]).ravel(), _as_float(curve["q95"]).ravel()
            if lo.size != median.size or hi.size != median.size:
                raise ValueError(f"curve {label!r}: q05/q95/median lengths differ "
                                 f"({lo.size}, {hi.size}, {median.size})")
            band = np.isfinite(lo) & np.isfinite(hi) & (lo > 0) & (hi > 0)
            ax.fill_between(t, np.where(band, lo, np.nan), np.where(band, hi, np.nan),
                            where=band, color=color, alpha=0.25, lw=0, label="_nolegend_")
    if not any_positive:
        ax.text(0.5, 0.5, "no finite data", transform=ax.transAxes, ha="center", va="center")
        ax.set_ylim(1e-3, 1.0)
    ax.set_yscale("log")
    ax.set_xlabel("time")
    ax.set_ylabel("relative error")
    ax.grid(True, which="major", alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    return fig


def error_vs_time(curves: Mapping, dt: float, path_stem, *, title: str | None = None) -> list[Path]:
    """Fig. 3: relative error vs. time k*dt, median line and 5-95 % band per label; returns the paths.

    `curves` is `{label: {"median": (K,), "q05": (K,), "q95": (K,)}}`; None/inf entries count as NaN.
    """
    return _save_and_close(error_vs_time_figure(curves, dt, title=title), path_stem)


def _as_states(x, k: int, what: str) -> np.ndarray:
    """`x` as a (K, d) float array, a (K,) array read as d=1; ValueError on a shape mismatch."""
    arr = np.asarray(x, dtype=float)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[0] != k:
        raise ValueError(f"{what} must be ({k}, d), got {np.shape(x)}")
    return arr


def trajectory_figure(t, x_true, x_pred, *, labels=("position", "velocity"), title: str | None = None) -> Figure:
    """Prediction(s) vs. truth for one initial condition, one subplot per state component."""
    t = np.asarray(t, dtype=float).ravel()
    truth = _as_states(x_true, t.size, "x_true")
    preds = dict(x_pred) if isinstance(x_pred, Mapping) else {"prediction": x_pred}
    preds = {name: _as_states(x, t.size, f"x_pred[{name!r}]") for name, x in preds.items()}
    for name, x in preds.items():
        if x.shape != truth.shape:
            raise ValueError(f"x_pred[{name!r}] has shape {x.shape}, x_true has {truth.shape}")
    d = truth.shape[1]
    names = [str(labels[i]) if i < len(labels) else f"$x_{{{i + 1}}}$" for i in range(d)]
    fig = Figure(figsize=(6.0, 2.2 * d + 0.4), layout="constrained")
    axes = fig.subplots(d, 1, sharex=True, squeeze=False)[:, 0]
    for i, ax in enumerate(axes):
        ax.plot(t, truth[:, i], color="k", lw=1.8, label="truth")
        for j, (name, x) in enumerate(preds.items()):
            ax.plot(t, x[:, i], ls="--", lw=1.3, color=_model_color(name, j), label=str(name))
        ax.set_ylabel(names[i])
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("time")
    if title:
        fig.suptitle(title)
    return fig


def trajectory_plot(t, x_true, x_pred, path_stem, *, labels=("position", "velocity"),
                    title: str | None = None) -> list[Path]:
    """Prediction vs. truth for one IC; `x_pred` is (K, d) or `{model: (K, d)}`; returns the paths."""
    return _save_and_close(trajectory_figure(t, x_true, x_pred, labels=labels, title=title), path_stem)


def run_error_vs_time(results: dict, path_stem) -> list[Path]:
    """A finished run's own error-vs-time figure, from its `results.json` contents."""
    name, system = results["config"]["model"]["name"], results["data"]["system"]
    return error_vs_time({name: results["evaluation"]["error_vs_time"]}, results["data"]["dt"], path_stem,
                         title=f"{system}: error vs time")
