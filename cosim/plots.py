"""Figures in the style of the paper's (IEEE): time [s] on the x-axis, stacked panels sharing it,
thin lines, legend, grid.

Everything here builds :class:`matplotlib.figure.Figure` objects with an Agg canvas attached, and
never touches pyplot's global state or the process-wide backend: importing this module does not
change how a user's own plots behave, and figures render headless. Inputs are trajectory DataFrames
in the format of :mod:`districtfr.cosim.metrics`. The panels of a run follow the plant's description
(its outputs' roles); lines in the (y1, y2) portrait are passed in by the caller.
"""

from __future__ import annotations

import math
import re
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib as mpl
import matplotlib.colors  # noqa: F401  (mpl.colors, mpl.patches, mpl.ticker below)
import matplotlib.patches  # noqa: F401
import matplotlib.ticker  # noqa: F401
import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from districtfr.core.plant import reference_name
from districtfr.cosim.metrics import target_shift

__all__ = ["plot_run", "plot_comparison", "plot_portrait", "save_figure", "RUN_COLORS"]

RUN_COLORS = ("tab:blue", "tab:green", "tab:orange", "tab:red", "tab:purple", "tab:brown")
"""Colours of overlaid runs, in order (the paper's Figs. 6–8 use blue, green, orange)."""

_STYLE = {
    "font.size": 8,
    "axes.labelsize": 8,
    "axes.titlesize": 8,
    "legend.fontsize": 7,
    "xtick.labelsize": 7,
    "ytick.labelsize": 7,
    "lines.linewidth": 0.8,
    "axes.linewidth": 0.6,
    "grid.linewidth": 0.4,
    "grid.alpha": 0.6,
    "legend.frameon": True,
    "legend.framealpha": 0.85,
    "font.family": "serif",
    "mathtext.fontset": "dejavuserif",
}
_REF_STYLE = {"color": "k", "linestyle": "--", "linewidth": 0.7}
# The band is shaded with solid grey edges, so that it never reads as a reference (black dashed).
_BAND_EDGE = {"color": "0.45", "linestyle": "-", "linewidth": 0.7}
_BAND_FILL = {"color": "0.5", "alpha": 0.12, "linewidth": 0}
#: line styles of the inputs of overlaid runs (u1 solid, u2 dash-dotted, …)
_INPUT_STYLES = ("-", "-.", ":", "--")
_DPI_PNG = 150
# Overlaid runs in a portrait: the earlier runs are drawn wider and underneath, the later ones
# narrower and in other line styles on top, so a run that coincides with another stays visible.
_PORTRAIT_WIDTHS = (2.0, 1.1, 0.9, 0.8)
_PORTRAIT_STYLES = ("-", "--", "-.", ":")
# where a legend of a panel goes: beside it, never over its data
_LEGEND_BESIDE = {"loc": "upper left", "bbox_to_anchor": (1.005, 1.0), "borderaxespad": 0.0}

# A line given to plot_portrait: (a, b, c, label) for a·y1_mw + b·y2_mjps = c.
LineSpec = tuple[float, float, float, str]


def _new_figure(figsize: tuple[float, float]) -> Figure:
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _color(i: int) -> str:
    return RUN_COLORS[i % len(RUN_COLORS)]


def _check_columns(traj: pd.DataFrame, cols: Sequence[str], label: str) -> None:
    missing = [c for c in cols if c not in traj.columns]
    if missing:
        raise ValueError(f"trajectory {label!r} lacks column(s) {missing}")


def _log_labels(ax, min_sep_pt: float) -> mpl.ticker.Formatter:
    """Tick labels for a log axis with 1-2-5 major ticks and unlabelled minor ticks by default:
    a minor tick is labelled only where it keeps ``min_sep_pt`` points from every other label, so
    that a view of less than a decade still has numbers and close ticks (0.8, 0.9, 1) never overlap.
    The choice is made at draw time from the axis height, so it holds at any figure size."""

    def chosen() -> set[float]:
        lo, hi = ax.get_ylim()
        if not (lo > 0 and hi > lo):
            return set()
        height_pt = ax.get_window_extent().height * 72.0 / ax.figure.dpi
        pt_per_decade = height_pt / math.log10(hi / lo)
        inside = [v for v in ax.yaxis.get_majorticklocs() if lo <= v <= hi]
        picked = list(inside)
        for v in sorted(v for v in ax.yaxis.get_minorticklocs() if lo <= v <= hi):
            if all(abs(math.log10(v / w)) * pt_per_decade >= min_sep_pt for w in picked):
                picked.append(v)
        return {round(v, 12) for v in picked if v not in inside}

    def minor(v: float, _pos: int) -> str:
        return f"{v:g}" if round(v, 12) in chosen() else ""

    return mpl.ticker.FuncFormatter(minor)


def _label(model, name: str) -> str:
    """The axis label of a variable: the description's own (``plot_labels``), else "stem [unit]"."""
    own = (getattr(model, "plot_labels", None) or {}).get(name)
    if own:
        return own
    unit = next((v.unit for v in (*model.outputs, *model.inputs) if v.name == name), "")
    stem = name.split("_", 1)[0]
    return f"{stem} [{unit}]" if unit and unit != "1" else stem


_SITE_STYLES = (":", "-.", (0, (5, 1)))


def _input_label(name: str) -> str:
    m = re.fullmatch(r"([A-Za-z]+)(\d+)", name)
    return f"${m.group(1)}_{m.group(2)}$" if m else name


def _panels(model) -> list[tuple[str, bool, bool]]:
    """(output, with its reference, with the band) of each output panel: the power, each set-point
    output, each band output (the plant description's roles)."""
    r = model.roles
    return ([(r.power, True, False)] + [(name, True, False) for name in r.setpoints]
            + [(name, False, True) for name in r.bands])


def _stacked(
    trajs: Mapping[str, pd.DataFrame],
    *,
    title: str | None,
    band_kpa: tuple[float, float] | None,
    single: bool,
    figsize: tuple[float, float] | None,
    model=None,
) -> Figure:
    if not trajs:
        raise ValueError("no trajectories to plot")
    if model is None:
        from districtfr.models import plant_model
        model = plant_model()
    panels = _panels(model)
    inputs = [v.name for v in model.inputs]
    need = ["t_s", *inputs]
    for name, with_ref, _ in panels:
        need += [reference_name(name), name] if with_ref else [name]
    for label, traj in trajs.items():
        _check_columns(traj, need, label)
    with_solve = any("solve_time_s" in tr.columns for tr in trajs.values())
    n_out = len(panels)
    n_panels = n_out + 1 + with_solve
    with mpl.rc_context(_STYLE):
        fig = _new_figure(figsize or (7.0, 1.45 * n_panels + 0.4))
        axes = list(np.atleast_1d(fig.subplots(n_panels, 1, sharex=True)))
        out_axes, ax_u = axes[:n_out], axes[n_out]
        first = next(iter(trajs.values()))
        t_ref = first["t_s"].to_numpy(float)

        for ax, (name, with_ref, _) in zip(out_axes, panels):
            if with_ref:
                ax.plot(t_ref, first[reference_name(name)], label="reference", **_REF_STYLE)
                shift = target_shift(first, name) if single else None
                if shift is not None:   # the target the controller moved to (offset-free), drawn
                    ax.plot(t_ref, first[reference_name(name)].to_numpy(float) + shift, color="0.45",
                            linestyle=(0, (1, 1)), linewidth=1.0, label="target used")
        for i, (label, traj) in enumerate(trajs.items()):
            t = traj["t_s"].to_numpy(float)
            c = _color(i)
            for ax, (name, _, banded) in zip(out_axes, panels):
                with_sites = single and banded and any(s in traj.columns for s in model.roles.sites)
                ax.plot(t, traj[name], color=c, label=f"{label} (mean)" if with_sites else label)
                if with_sites:   # each site against the band: the supply contract is per site
                    for j, site in enumerate(s for s in model.roles.sites if s in traj.columns):
                        ax.plot(t, traj[site], color=_color(j + 1), linewidth=0.8,
                                linestyle=_SITE_STYLES[j % len(_SITE_STYLES)], label=site.split("_", 1)[0])
            for j, u in enumerate(inputs):
                if single:
                    ax_u.plot(t, traj[u], color=_color(j), label=_input_label(u), drawstyle="steps-post")
                else:
                    ax_u.plot(t, traj[u], color=c, linestyle=_INPUT_STYLES[j % len(_INPUT_STYLES)],
                              label=f"{label}: {_input_label(u)}", drawstyle="steps-post")
            if with_solve and "solve_time_s" in traj.columns:
                st = pd.to_numeric(traj["solve_time_s"], errors="coerce").to_numpy(float) * 1e3
                ok = np.isfinite(st) & (st > 0)  # log axis: drop steps without a solve
                axes[-1].plot(t[ok], st[ok], color=c, linestyle="none", marker=".", markersize=1.5, label=label)

        band_handles: dict = {}
        if band_kpa is not None:
            lo, hi = sorted(float(b) for b in band_kpa)
            for ax, (name, _, banded) in zip(out_axes, panels):
                if not banded:
                    continue
                band_label = f"{name.split('_', 1)[0]} band"
                ax.axhspan(lo, hi, zorder=0.5, **_BAND_FILL)
                for bound in (lo, hi):
                    ax.axhline(bound, gid=band_label, zorder=1.5, **_BAND_EDGE)
                band_handles[ax] = mpl.patches.Patch(facecolor=mpl.colors.to_rgba(_BAND_FILL["color"], 0.25),
                                                     edgecolor=_BAND_EDGE["color"], linewidth=0.7, label=band_label)

        for ax, (name, _, _) in zip(out_axes, panels):
            ax.set_ylabel(_label(model, name))
        ax_u.set_ylabel("input $u$ [-]" if all(re.fullmatch(r"u\d+", u) for u in inputs) else "input [-]")
        panel_tags = [f"({chr(ord('a') + i)})" for i in range(n_panels)]
        if with_solve:
            ax_st = axes[-1]
            ax_st.set_yscale("log")
            # Plain numbers ("2", "5", "10") read better than "2×10^0" over the narrow spans of
            # solve times.
            ax_st.yaxis.set_major_locator(mpl.ticker.LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
            ax_st.yaxis.set_major_formatter(mpl.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
            ax_st.yaxis.set_minor_formatter(_log_labels(ax_st, 1.6 * _STYLE["ytick.labelsize"]))
            ax_st.set_ylabel("solve time [ms]")
        for ax, tag in zip(axes, panel_tags):
            ax.grid(True, which="major")
            ax.text(0.005, 0.96, tag, transform=ax.transAxes, va="top", ha="left", fontweight="bold",
                    bbox={"boxstyle": "square,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.7})
        if single:
            # Legends beside their panels: inside, they cover the curves wherever those go.
            for ax in axes:
                handles, labels = ax.get_legend_handles_labels()
                if ax in band_handles:
                    handles.append(band_handles[ax])
                if handles:
                    ax.legend(handles=handles, **_LEGEND_BESIDE)
        else:
            # One legend of the runs above the panels: per-panel legends with several long run
            # labels would cover the curves. The inputs' panel only says which line style is which
            # input, beside the panel.
            handles, labels = out_axes[0].get_legend_handles_labels()
            handles += list(band_handles.values())
            # the title goes on the legend: constrained layout stacks a suptitle and an outside
            # legend on top of each other
            fig.legend(handles=handles, loc="outside upper center", ncol=min(len(handles), 3),
                       title=title, title_fontsize=9)
            ax_u.legend(handles=[Line2D([], [], color="k", linestyle=_INPUT_STYLES[j % len(_INPUT_STYLES)],
                                        label=_input_label(u)) for j, u in enumerate(inputs)],
                        **_LEGEND_BESIDE)
        axes[-1].set_xlabel("time [s]")
        axes[-1].set_xlim(min(tr["t_s"].min() for tr in trajs.values()), max(tr["t_s"].max() for tr in trajs.values()))
        if title and single:
            fig.suptitle(title)
    return fig


def plot_run(
    traj: pd.DataFrame,
    *,
    title: str | None = None,
    band_kpa: tuple[float, float] | None = None,
    label: str | None = None,
    figsize: tuple[float, float] | None = None,
    model=None,
) -> Figure:
    """One run as stacked panels over time [s], laid out from the plant's description ``model``
    (:class:`~districtfr.core.plant.PlantModel`; default: the default plant's).

    One panel per output role: the power with its reference, each set-point output with its
    reference, each band output with the band ``band_kpa`` (shaded; ``None``, the default: none
    drawn); then the inputs (held per step) and, if ``traj`` has ``solve_time_s``, the solve time per
    step [ms], log scale. For the two-site plant: (a) y1 [MW], (b) y2 [MJ/s], (c) mean pressure
    [kPa], (d) u1, u2, (e) solve time.

    ``traj`` is a trajectory DataFrame (see :mod:`districtfr.cosim.metrics`); ``label`` names the run in the
    legend (default "run"); ``figsize`` in inches (default 7 in wide, double column).
    """
    return _stacked({label or "run": traj}, title=title, band_kpa=band_kpa, single=True, figsize=figsize,
                    model=model)


def plot_comparison(
    trajs: Mapping[str, pd.DataFrame],
    *,
    title: str | None = None,
    band_kpa: tuple[float, float] | None = None,
    figsize: tuple[float, float] | None = None,
    model=None,
) -> Figure:
    """Several runs overlaid on the panels of :func:`plot_run` (the paper's Figs. 6–8 style).

    ``trajs`` maps legend label → trajectory DataFrame; colours follow :data:`RUN_COLORS` in the
    mapping's order (blue, green, orange, …). The references drawn are those of the first run. In
    the inputs' panel each input has its line style (u1 solid, u2 dash-dotted), in each run's colour.
    """
    return _stacked(dict(trajs), title=title, band_kpa=band_kpa, single=False, figsize=figsize, model=model)


def _normalize_line(spec: Sequence, what: str) -> LineSpec:
    if len(spec) == 4:
        a, b, c, label = spec
    elif len(spec) == 2 and len(spec[0]) == 3:
        (a, b, c), label = spec
    else:
        raise ValueError(f"{what} must be (a, b, c, label) or ((a, b, c), label), got {spec!r}")
    a, b, c = float(a), float(b), float(c)
    if a == 0.0 and b == 0.0:
        raise ValueError(f"{what}: a and b are both zero")
    return a, b, c, str(label)


def _segment(
    a: float, b: float, c: float, xlim: tuple[float, float], ylim: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray, bool]:
    """End points of a·x + b·y = c clipped to the box, and whether the line crosses the box at all.

    A line that misses the box still gets a segment (the box's x- or y-span, whichever keeps it
    closest), so it exists in the Axes, but the caller hides its text label."""
    pts = []
    if b != 0.0:
        for x in xlim:
            pts.append((x, (c - a * x) / b))
    if a != 0.0:
        for y in ylim:
            pts.append(((c - b * y) / a, y))
    tol_x = 1e-12 * max(1.0, abs(xlim[0]), abs(xlim[1]))
    tol_y = 1e-12 * max(1.0, abs(ylim[0]), abs(ylim[1]))
    inside = [
        (x, y)
        for x, y in pts
        if xlim[0] - tol_x <= x <= xlim[1] + tol_x and ylim[0] - tol_y <= y <= ylim[1] + tol_y
    ]
    if len(inside) >= 2:
        # Order along the line's direction (−b, a) and keep the extremes (corners give duplicates).
        inside.sort(key=lambda q: -b * q[0] + a * q[1])
        (x0, y0), (x1, y1) = inside[0], inside[-1]
        return np.array([x0, x1]), np.array([y0, y1]), True
    if abs(a) * (xlim[1] - xlim[0]) <= abs(b) * (ylim[1] - ylim[0]):
        x = np.array(xlim, dtype=float)
        return x, (c - a * x) / b, False
    y = np.array(ylim, dtype=float)
    return (c - b * y) / a, y, False


def _label_spot(x: np.ndarray, y: np.ndarray, xd: np.ndarray, yd: np.ndarray,
                xlim: tuple[float, float], ylim: tuple[float, float], k: int) -> tuple[float, float]:
    """A point on the segment (x, y) for its label: of a few candidates along it, the one farthest
    (in axes fractions) from the data points (xd, yd); ``k`` staggers ties between lines."""
    sx, sy = xlim[1] - xlim[0], ylim[1] - ylim[0]
    fractions = (0.08, 0.92, 0.25, 0.75, 0.5, 0.15 + 0.1 * (k % 5))
    best, spot = -1.0, (float(x[0]), float(y[0]))
    for f in fractions:
        xm, ym = x[0] + f * (x[1] - x[0]), y[0] + f * (y[1] - y[0])
        d = float(np.min(np.hypot((xd - xm) / sx, (yd - ym) / sy))) if xd.size else 1.0
        if d > best + 1e-9:
            best, spot = d, (float(xm), float(ym))
    return spot


def plot_portrait(
    trajs: Mapping[str, pd.DataFrame],
    *,
    equilibrium_line: Sequence,
    input_limit_lines: Sequence[Sequence],
    points: Mapping[str, tuple[float, float]] | None = None,
    title: str | None = None,
    figsize: tuple[float, float] = (6.4, 5.6),
    margin: float = 0.08,
) -> Figure:
    """(y1 [MW], y2 [MJ/s]) phase portrait, as the paper's Fig. 9.

    Parameters
    ----------
    trajs : mapping label → trajectory DataFrame
        Each drawn as a line of y2_mjps against y1_mw, colours as :data:`RUN_COLORS`; the first
        widest and underneath, later ones narrower and dashed, dash-dotted, … on top, so that runs
        that coincide (e.g. before a constraint becomes active) are all visible.
    equilibrium_line : (a, b, c, label) or ((a, b, c), label)
        The line a·y1_mw + b·y2_mjps = c of the plant's equilibria; red dotted, in the legend.
    input_limit_lines : sequence of (a, b, c, label) or ((a, b, c), label)
        Input-limit lines (e.g. label "u1 = 0.6"), black dashed, labelled on the plot next to the
        line. The caller computes them (this module does not know the plant).
    points : mapping label → (y1_mw, y2_mjps), optional
        Marked and labelled points (e.g. "A", "B").
    figsize : inches (default 6.4 × 5.6: 960 × 840 px at the saved 150 dpi); margin : fraction of the
        data range added around the trajectories and points.

    The axes limits are set from the trajectories and points (plus ``margin``) and the lines are
    clipped to that box, so a far-away line does not shrink the data; line and point labels are
    kept inside the axes. The legend is below the axes (never over the data); a long title is
    wrapped. Line2D objects carry the labels given, so tests and callers can find them in
    ``ax.get_lines()``.
    """
    eq = _normalize_line(equilibrium_line, "equilibrium_line")
    limits = [_normalize_line(s, f"input_limit_lines[{i}]") for i, s in enumerate(input_limit_lines)]
    points = dict(points or {})
    xs, ys = [], []
    for label, traj in trajs.items():
        _check_columns(traj, ("y1_mw", "y2_mjps"), label)
        xs.append(traj["y1_mw"].to_numpy(float))
        ys.append(traj["y2_mjps"].to_numpy(float))
    for x, y in points.values():
        xs.append(np.array([x], float))
        ys.append(np.array([y], float))
    if not xs:
        raise ValueError("nothing to plot: give at least one trajectory or point")
    x_all, y_all = np.concatenate(xs), np.concatenate(ys)
    x_all, y_all = x_all[np.isfinite(x_all)], y_all[np.isfinite(y_all)]

    def padded(v: np.ndarray) -> tuple[float, float]:
        lo, hi = float(v.min()), float(v.max())
        span = hi - lo if hi > lo else max(abs(hi), 1.0) * 0.1
        return lo - margin * span, hi + margin * span

    xlim, ylim = padded(x_all), padded(y_all)

    def inward(x: float, y: float, pad: float) -> dict:
        """Text placement for a label at (x, y): offset and alignment towards the box's centre, so
        that the text stays inside the axes."""
        right = x > 0.5 * (xlim[0] + xlim[1])
        top = y > 0.5 * (ylim[0] + ylim[1])
        return {"xytext": (-pad if right else pad, -pad if top else pad), "textcoords": "offset points",
                "ha": "right" if right else "left", "va": "top" if top else "bottom"}

    with mpl.rc_context(_STYLE):
        fig = _new_figure(figsize)
        ax = fig.add_subplot(1, 1, 1)
        handles = []
        widths = _PORTRAIT_WIDTHS if len(trajs) > 1 else _PORTRAIT_WIDTHS[1:]
        for i, (label, traj) in enumerate(trajs.items()):
            (h,) = ax.plot(traj["y1_mw"], traj["y2_mjps"], color=_color(i), label=label,
                           linewidth=widths[min(i, len(widths) - 1)],
                           linestyle=_PORTRAIT_STYLES[i % len(_PORTRAIT_STYLES)], zorder=2.0 + 0.01 * i)
            handles.append(h)
        a, b, c, label = eq
        x, y, _ = _segment(a, b, c, xlim, ylim)
        (h,) = ax.plot(x, y, color="red", linestyle=":", linewidth=1.0, label=label, zorder=2.2)
        handles.append(h)
        for k, (a, b, c, label) in enumerate(limits):
            x, y, crosses = _segment(a, b, c, xlim, ylim)
            ax.plot(x, y, color="k", linestyle="--", linewidth=0.7, label=label, zorder=2.2)
            # Text on the visible part of the line where it is farthest from the data (a limit line
            # is where a constrained run travels); a line outside the box keeps its (hidden) text
            # for lookup.
            xm, ym = _label_spot(x, y, x_all, y_all, xlim, ylim, k)
            ax.annotate(
                # under the runs: a label's box must not hide a trajectory passing by
                label, (xm, ym), fontsize=7, visible=crosses, annotation_clip=True, zorder=1.9,
                bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.8},
                **inward(xm, ym, 3),
            )
        for label, (px, py) in points.items():
            ax.plot(
                [px], [py], marker="o", markersize=4, color="k", linestyle="none", label=f"point {label}", zorder=4
            )
            ax.annotate(label, (px, py), fontweight="bold", zorder=4,
                        bbox={"boxstyle": "round,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.7},
                        **inward(px, py, 4))
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        ax.set_xlabel("$y_1$ [MW]")
        ax.set_ylabel("$y_2$ [MJ/s]")
        ax.grid(True)
        fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 3))
        if title:
            # wrapped to the figure's width: a title wider than the figure is cut at its edges
            width_chars = max(20, int(figsize[0] * 72 / (0.55 * _STYLE["axes.titlesize"] * 1.2)))
            ax.set_title("\n".join(textwrap.wrap(title, width_chars)))
    return fig


def save_figure(fig: Figure, path_stem: str | Path) -> tuple[Path, Path]:
    """Write ``<path_stem>.png`` (150 dpi) and ``<path_stem>.pdf``; create the parent directory.

    A ``.png`` or ``.pdf`` suffix on ``path_stem`` is replaced. Returns (png_path, pdf_path).
    """
    stem = Path(path_stem)
    if stem.suffix.lower() in (".png", ".pdf"):
        stem = stem.with_suffix("")
    stem.parent.mkdir(parents=True, exist_ok=True)
    if not isinstance(fig.canvas, FigureCanvasAgg):
        FigureCanvasAgg(fig)
    png = stem.parent / (stem.name + ".png")
    pdf = stem.parent / (stem.name + ".pdf")
    fig.savefig(png, dpi=_DPI_PNG)
    fig.savefig(pdf)
    return png, pdf
