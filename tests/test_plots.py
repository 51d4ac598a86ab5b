"""The plotting module: files written, non-finite values dropped and reported, odd inputs survive."""

import numpy as np
import pytest

from tcblran_studies import plots
from tcblran_studies.grid import NOISES, PAPER_MODELS, SYSTEMS

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def assert_written(paths, stem):
    """`paths` are exactly `<stem>.png` and `<stem>.pdf`, both non-empty, valid PNG and PDF."""
    assert [str(p) for p in paths] == [f"{stem}.png", f"{stem}.pdf"]
    png, pdf = (p.read_bytes() for p in paths)
    assert len(png) > len(PNG_MAGIC) and png.startswith(PNG_MAGIC)
    assert len(pdf) > 4 and pdf.startswith(b"%PDF")


def make_errors(seed=0, n=30):
    """Every system x noise x paper model, log-normal errors; pendulum/20db/blran has 2 inf and 1 NaN."""
    rng = np.random.default_rng(seed)
    errors = {s: {noise: {m: np.exp(rng.normal(-3 + i, 1.0, n)) for i, m in enumerate(PAPER_MODELS)}
                  for noise in NOISES} for s in SYSTEMS}
    errors["pendulum"]["20db"]["blran"][:3] = [np.inf, np.nan, np.inf]
    return errors


def figure_texts(fig):
    """Every free text and x tick label in `fig`."""
    return [t.get_text() for ax in fig.axes for t in [*ax.texts, *ax.get_xticklabels()]]


def test_finite_values_drops_and_counts_non_finite():
    vals, n = plots.finite_values([1.0, np.inf, np.nan, 2.0, -np.inf])
    np.testing.assert_array_equal(vals, [1.0, 2.0])
    assert n == 3
    vals, n = plots.finite_values([[0.5, None], [0.25, 1.0]])  # None is non-finite; 2-D is flattened
    np.testing.assert_array_equal(vals, [0.5, 0.25, 1.0])
    assert n == 1
    vals, n = plots.finite_values([])
    assert vals.size == 0 and n == 0


def test_dropped_counts_matches_the_errors():
    counts = plots.dropped_counts(make_errors())
    assert counts["pendulum"]["20db"]["blran"] == 3
    assert sum(n for s in counts.values() for nz in s.values() for n in nz.values()) == 3


def test_error_boxplots_writes_png_and_pdf_for_all_systems_and_noises(tmp_path):
    stem = tmp_path / "nested" / "dir" / "fig2"  # parent folders are created
    assert_written(plots.error_boxplots(make_errors(), stem, title="Fig. 2"), stem)


def test_error_boxplots_layout_and_dropped_annotation():
    fig = plots.error_boxplots_figure(make_errors())
    assert len(fig.axes) == len(SYSTEMS) * len(NOISES)
    titles = [ax.get_title() for ax in fig.axes]
    assert titles[:2] == ["pendulum, clean", "pendulum, 20 dB SNR"] and titles[-1] == "duffing, 20 dB SNR"
    assert all(ax.get_yscale() == "log" for ax in fig.axes)
    assert fig.axes[0].get_ylabel() == "time-averaged relative error"
    assert [t.get_text() for t in fig.axes[0].get_xticklabels()] == ["BLRAN\nn=30", "tcBLRAN\nn=30"]
    noisy = fig.axes[1].get_xticklabels()  # pendulum, 20 dB
    assert [t.get_text() for t in noisy] == ["BLRAN\nn=27\n3 non-finite dropped", "tcBLRAN\nn=30"]
    assert noisy[0].get_color() != noisy[1].get_color()  # the dropped count is highlighted
    assert sum("non-finite dropped" in t for t in figure_texts(fig)) == 1


def test_error_boxplots_peers_are_dashed_lines_with_a_legend(tmp_path):
    peers = {s: {noise: {"DMDc": 0.3, "eDMDc": 0.05} for noise in NOISES} for s in SYSTEMS}
    peers["vdp"]["clean"]["DMDc"] = np.inf  # a non-finite peer is skipped, not drawn
    fig = plots.error_boxplots_figure(make_errors(), peers=peers)
    dashed = [ln for ax in fig.axes for ln in ax.get_lines() if ln.get_linestyle() == "--"]
    assert len(dashed) == 2 * len(SYSTEMS) * len(NOISES) - 1
    assert [t.get_text() for t in fig.legends[0].get_texts()] == ["DMDc", "eDMDc"]
    stem = tmp_path / "fig4"
    assert_written(plots.error_boxplots(make_errors(), stem, peers=peers), stem)


def test_error_boxplots_survives_all_non_finite_and_missing_panels(tmp_path):
    errors = {"duffing": {"clean": {"blran": [np.inf, np.nan], "tcblran": [0.1, 0.2, np.nan]},
                          "20db": {"blran": [], "tcblran": [np.inf]}},
              "vdp": {"clean": {"tcblran": [0.01, 0.02]}}}  # no 20db panel, no blran box
    fig = plots.error_boxplots_figure(errors)
    texts = figure_texts(fig)
    assert "BLRAN\nn=0\n2 non-finite dropped" in texts and "no finite data" in texts
    stem = tmp_path / "fig5"
    assert_written(plots.error_boxplots(errors, stem), stem)
    with pytest.raises(ValueError, match="empty"):
        plots.error_boxplots({}, tmp_path / "none")


def test_error_vs_time_handles_none_and_inf(tmp_path):
    k = 50
    median = np.geomspace(1e-3, 1e-1, k)
    curves = {
        "BLRAN": {"median": [None if i % 7 == 0 else float(v) for i, v in enumerate(2 * median)],
                  "q05": [None] * 5 + list(median[5:]), "q95": list(np.r_[4 * median[:-1], np.inf])},
        "tcBLRAN": {"median": median, "q05": median / 2, "q95": median * 2},
        "blown up": {"median": [None] * k, "q05": [np.inf] * k, "q95": [np.nan] * k},
    }
    fig = plots.error_vs_time_figure(curves, 0.01)
    ax = fig.axes[0]
    assert ax.get_yscale() == "log"
    assert np.isclose(ax.get_lines()[0].get_xdata()[-1], (k - 1) * 0.01)
    assert [t.get_text() for t in ax.get_legend().get_texts()] == list(curves)
    stem = tmp_path / "fig3"
    assert_written(plots.error_vs_time(curves, 0.01, stem, title="Fig. 3"), stem)


def test_error_vs_time_all_none_and_length_mismatch(tmp_path):
    stem = tmp_path / "empty"
    assert_written(plots.error_vs_time({"x": {"median": [None, None], "q05": [None] * 2,
                                              "q95": [None] * 2}}, 0.1, stem), stem)
    with pytest.raises(ValueError, match="lengths differ"):
        plots.error_vs_time_figure({"x": {"median": [1, 2, 3], "q05": [1, 2], "q95": [1, 2, 3]}}, 0.1)


def test_trajectory_plot_array_and_dict(tmp_path):
    t = np.linspace(0, 2, 40)
    x_true = np.stack([np.sin(t), np.cos(t)], axis=1)
    stem = tmp_path / "traj_one"
    assert_written(plots.trajectory_plot(t, x_true, x_true + 0.01, stem, title="IC 0"), stem)
    preds = {"BLRAN": x_true + 0.05, "tcBLRAN": x_true - 0.01}
    fig = plots.trajectory_figure(t, x_true, preds)
    assert [ax.get_ylabel() for ax in fig.axes] == ["position", "velocity"]
    assert [len(ax.get_lines()) for ax in fig.axes] == [3, 3]
    stem = tmp_path / "traj_many"
    assert_written(plots.trajectory_plot(t, x_true, preds, stem), stem)


def test_trajectory_plot_extra_states_and_bad_shapes(tmp_path):
    t = np.arange(10) * 0.1
    x = np.zeros((10, 3))
    assert [ax.get_ylabel() for ax in plots.trajectory_figure(t, x, x).axes][2] == "$x_{3}$"
    with pytest.raises(ValueError, match="x_pred"):
        plots.trajectory_plot(t, x, {"BLRAN": x[:, :2]}, tmp_path / "bad")
    with pytest.raises(ValueError, match="x_true"):
        plots.trajectory_plot(t, x[:5], x, tmp_path / "bad")


def test_the_same_figure_is_the_same_bytes_a_second_later(tmp_path, monkeypatch):
    import time

    monkeypatch.delenv("SOURCE_DATE_EPOCH", raising=False)
    first = plots.error_boxplots(make_errors(), tmp_path / "a" / "box")
    time.sleep(1.1)  # a date in the file would now differ
    second = plots.error_boxplots(make_errors(), tmp_path / "b" / "box")
    assert [p.read_bytes() for p in first] == [p.read_bytes() for p in second]
