"""Tests of districtfr.cosim.plots: every figure builds from a small synthetic trajectory and saves as PNG and
PDF; the portrait draws exactly the lines it is given; no pyplot state is created."""

from __future__ import annotations

import sys

import matplotlib
import numpy as np
import pandas as pd
import pytest
from matplotlib.figure import Figure

from districtfr.cosim.plots import RUN_COLORS, plot_comparison, plot_portrait, plot_run, save_figure

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: the paper's supply-agreement band [kPa] (the figures draw the band they are given)
BAND = (730.0, 830.0)


def _traj(phase: float = 0.0, with_solve: bool = True) -> pd.DataFrame:
    t = np.arange(-20.0, 200.0, 2.0)
    regd = np.where(t < 0, 0.0, np.sin(t / 30.0 + phase))
    df = pd.DataFrame(
        {
            "t_s": t,
            "y1_ref_mw": 5.0 + 2.0 * regd,
            "y1_mw": 5.0 + 1.9 * regd,
            "y2_ref_mjps": 1.686667,
            "y2_mjps": 1.686667 + 0.2 * np.cos(t / 40.0),
            "pressure_kpa": 780.0 + 60.0 * np.sin(t / 50.0),
            "u1": np.clip(0.5 + 0.6 * regd, 0.0, 1.0),
            "u2": 0.42 + 0.1 * regd,
        }
    )
    if with_solve:
        st = 1e-3 * (2.0 + np.abs(np.sin(t)))
        st[t < 0] = np.nan  # no solves recorded in the warm-up
        df["solve_time_s"] = st
    return df


def _assert_saved(fig: Figure, stem) -> None:
    png, pdf = save_figure(fig, stem)
    assert png.suffix == ".png" and pdf.suffix == ".pdf"
    assert png.stat().st_size > 1000 and pdf.stat().st_size > 1000
    assert png.read_bytes()[:8] == PNG_MAGIC
    assert pdf.read_bytes()[:5] == b"%PDF-"


def test_plot_run_panels_and_files(tmp_path):
    traj = _traj()
    fig = plot_run(traj, title="test run", label="LTV-MPC", band_kpa=BAND)
    axes = fig.get_axes()
    assert len(axes) == 5
    assert axes[-1].get_xlabel() == "time [s]"
    assert axes[4].get_yscale() == "log"
    # (a): reference first, then the run, with the data given.
    ref, run = axes[0].get_lines()[:2]
    np.testing.assert_array_equal(ref.get_ydata(), traj["y1_ref_mw"])
    np.testing.assert_array_equal(run.get_ydata(), traj["y1_mw"])
    assert run.get_label() == "LTV-MPC"
    # (c): the two band limits are horizontal lines at 730 and 830 kPa, not in the reference's style.
    band_lines = [line for line in axes[2].get_lines() if line.get_gid() == "pressure band"]
    assert sorted(float(line.get_ydata()[0]) for line in band_lines) == [730.0, 830.0]
    assert all(line.get_linestyle() != ref.get_linestyle() or not matplotlib.colors.same_color(
        line.get_color(), ref.get_color()) for line in band_lines)
    # (e): NaN solve times of the warm-up are dropped, the rest shown in ms.
    st_line = axes[4].get_lines()[0]
    np.testing.assert_allclose(st_line.get_ydata(), traj["solve_time_s"].dropna() * 1e3)
    _assert_saved(fig, tmp_path / "out" / "run")


def test_plot_run_without_solve_times_has_four_panels(tmp_path):
    fig = plot_run(_traj(with_solve=False), band_kpa=None)
    assert len(fig.get_axes()) == 4
    assert not [ln for ln in fig.get_axes()[2].get_lines() if ln.get_gid() == "pressure band"]
    _assert_saved(fig, tmp_path / "run4.png")  # a suffix on the stem is replaced
    assert (tmp_path / "run4.pdf").is_file()


def test_plot_comparison_overlays_runs_in_order(tmp_path):
    runs = {"proposed": _traj(0.0), "NMPC": _traj(0.3), "authors": _traj(0.6, with_solve=False)}
    fig = plot_comparison(runs, title="comparison", band_kpa=BAND)
    ax_y1 = fig.get_axes()[0]
    lines = {ln.get_label(): ln for ln in ax_y1.get_lines()}
    for i, (label, traj) in enumerate(runs.items()):
        assert matplotlib.colors.same_color(lines[label].get_color(), RUN_COLORS[i])
        np.testing.assert_array_equal(lines[label].get_ydata(), traj["y1_mw"])
    assert matplotlib.colors.same_color(RUN_COLORS[:3], ["tab:blue", "tab:green", "tab:orange"])
    # Solve-time panel: only the two runs that recorded solve times.
    assert len(fig.get_axes()[4].get_lines()) == 2
    _assert_saved(fig, tmp_path / "cmp")


def test_plot_portrait_draws_given_lines(tmp_path):
    runs = {"u1 ≤ 1": _traj(0.0), "u1 ≤ 0.6": _traj(0.5)}
    # Lines in MW and MJ/s: a·y1 + b·y2 = c (caller-computed; values here are arbitrary but cross
    # the data box of the trajectories).
    eq = (0.5, 1.0, 4.2, "equilibria")
    limits = [(0.77, 1.0, 5.6, "u1 = 0.6"), ((-0.308, 1.0), 0.0)]  # second one malformed on purpose
    with pytest.raises(ValueError, match="input_limit_lines"):
        plot_portrait(runs, equilibrium_line=eq, input_limit_lines=limits)
    limits = [(0.77, 1.0, 5.6, "u1 = 0.6"), ((-0.308, 1.0, 0.2), "u2 = 1"), (1.0, 0.0, 6.5, "vertical")]
    fig = plot_portrait(runs, equilibrium_line=eq, input_limit_lines=limits,
                        points={"A": (5.0, 1.69), "B": (5.45, 1.6)})
    (ax,) = fig.get_axes()
    assert ax.get_xlabel() == "$y_1$ [MW]" and ax.get_ylabel() == "$y_2$ [MJ/s]"
    by_label = {ln.get_label(): ln for ln in ax.get_lines()}

    def check(line, a, b, c):
        x, y = np.asarray(line.get_xdata(), float), np.asarray(line.get_ydata(), float)
        assert x.size == 2
        np.testing.assert_allclose(a * x + b * y, c, rtol=0, atol=1e-12)

    eq_line = by_label["equilibria"]
    check(eq_line, 0.5, 1.0, 4.2)
    assert eq_line.get_linestyle() == ":" and matplotlib.colors.same_color(eq_line.get_color(), "red")
    for a, b, c, label in [(0.77, 1.0, 5.6, "u1 = 0.6"), (-0.308, 1.0, 0.2, "u2 = 1"), (1.0, 0.0, 6.5, "vertical")]:
        line = by_label[label]
        check(line, a, b, c)
        assert line.get_linestyle() == "--" and matplotlib.colors.same_color(line.get_color(), "k")
        assert label in [t.get_text() for t in ax.texts]
    # Trajectories drawn as given; points labelled.
    np.testing.assert_array_equal(by_label["u1 ≤ 0.6"].get_xdata(), runs["u1 ≤ 0.6"]["y1_mw"])
    assert {"A", "B"} <= {t.get_text() for t in ax.texts}
    np.testing.assert_allclose(by_label["point B"].get_xydata(), [[5.45, 1.6]])
    # Limits come from the data, not from the lines.
    x0, x1 = ax.get_xlim()
    assert x0 <= min(r["y1_mw"].min() for r in runs.values()) and x1 >= 5.45
    assert x1 < 8.0
    (legend,) = fig.legends
    legend_labels = [t.get_text() for t in legend.get_texts()]
    assert legend_labels == ["u1 ≤ 1", "u1 ≤ 0.6", "equilibria"]
    _assert_saved(fig, tmp_path / "portrait")


def test_no_pyplot_state_created():
    """The module builds Figures with their own Agg canvas; it must not register figures with
    pyplot (which would leak memory in long batch runs and pick a GUI backend)."""
    plot_run(_traj())
    if "matplotlib.pyplot" in sys.modules:
        import matplotlib.pyplot as plt

        assert plt.get_fignums() == []


# ------------------------------------------------------------------------- layout, checked on the
# rendered figure: what a reader sees must not overlap or be cut


def _boxes(fig):
    fig.canvas.draw()
    return fig.canvas.get_renderer(), fig.bbox


def _overlap(a, b) -> bool:
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


def _legends(fig):
    return list(fig.legends) + [ax.get_legend() for ax in fig.get_axes() if ax.get_legend()]


@pytest.mark.parametrize("kind", ["run", "comparison"])
def test_stacked_figures_reference_and_band_are_told_apart_and_legends_cover_no_data(kind):
    runs = {"proposed": _traj(0.0), "a second run with a long label": _traj(0.4)}
    fig = (plot_run(runs["proposed"], title="t", band_kpa=BAND) if kind == "run"
           else plot_comparison(runs, title="t", band_kpa=BAND))
    renderer, page = _boxes(fig)
    entries = {}
    for leg in _legends(fig):
        for handle, text in zip(leg.legend_handles, leg.get_texts()):
            entries[text.get_text()] = handle
        box = leg.get_window_extent(renderer)
        assert page.x0 - 1 <= box.x0 and box.x1 <= page.x1 + 1 and box.y1 <= page.y1 + 1
        for ax in fig.get_axes():  # beside or above the panels, never over the data
            assert not _overlap(box, ax.get_window_extent(renderer)), (kind, [t.get_text() for t in leg.get_texts()])
    ref, band = entries["reference"], entries["pressure band"]
    assert isinstance(band, matplotlib.patches.Patch)  # a shaded band, not a second dashed line
    assert isinstance(ref, matplotlib.lines.Line2D) and ref.get_linestyle() == "--"


@pytest.mark.parametrize("scale", [(0.8, 1.9), (0.75, 3.5), (0.5, 40.0), (0.95, 1.05)])
def test_solve_time_labels_do_not_overlap(scale):
    lo, hi = scale
    traj = _traj()
    st = np.linspace(lo, hi, len(traj)) * 1e-3
    traj["solve_time_s"] = st
    fig = plot_run(traj)
    renderer, _ = _boxes(fig)
    ax = fig.get_axes()[4]
    labels = [t for t in ax.yaxis.get_ticklabels(which="both") if t.get_visible() and t.get_text()
              and ax.get_ylim()[0] <= t.get_position()[1] <= ax.get_ylim()[1]]
    assert len(labels) >= 2, "a solve-time axis needs at least two numbers to be read"
    boxes = [t.get_window_extent(renderer) for t in labels]
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            assert not _overlap(boxes[i], boxes[j]), (labels[i].get_text(), labels[j].get_text())


def test_portrait_is_large_uncut_and_shows_coinciding_runs(tmp_path):
    same = _traj(0.0)
    runs = {"first": same, "second, on top of the first": same.copy()}
    title = "A long portrait title that would not fit on one line of the figure at its font size, so wrapped"
    fig = plot_portrait(runs, equilibrium_line=(0.5, 1.0, 4.2, "equilibria"),
                        input_limit_lines=[(0.77, 1.0, 5.6, "u1 = 0.6"), (1.0, 0.0, 5.2, "vertical")],
                        points={"A": (5.0, 1.69), "B": (6.8, 1.88)}, title=title)
    png, _ = save_figure(fig, tmp_path / "p")
    import struct
    width, height = struct.unpack(">II", png.read_bytes()[16:24])
    assert width >= 900 and height >= 700
    renderer, page = _boxes(fig)
    (ax,) = fig.get_axes()
    axbox = ax.get_window_extent(renderer)
    t = ax.title.get_window_extent(renderer)
    assert page.x0 <= t.x0 and t.x1 <= page.x1 and t.y1 <= page.y1
    for text in ax.texts:  # line and point labels inside the axes
        if text.get_visible():
            b = text.get_window_extent(renderer)
            assert axbox.x0 <= b.x0 and b.x1 <= axbox.x1 and axbox.y0 <= b.y0 and b.y1 <= axbox.y1, text.get_text()
    (legend,) = fig.legends
    assert not _overlap(legend.get_window_extent(renderer), axbox)
    # the earlier run is wider and underneath; the later in another line style on top
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    first, second = lines["first"], lines["second, on top of the first"]
    assert first.get_linewidth() > second.get_linewidth()
    assert first.get_zorder() < second.get_zorder() and first.get_linestyle() != second.get_linestyle()
