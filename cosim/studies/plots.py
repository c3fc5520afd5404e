"""Figures of studies: a metric over two sweep axes (heat map), a metric against one axis (curves),
and the capability figure of :mod:`districtfr.cosim.studies.capacity` (capacity against heat demand per formulation).

Like :mod:`districtfr.cosim.plots`, no pyplot state is touched (``Figure`` objects on the Agg canvas); save with
:func:`districtfr.cosim.plots.save_figure`.
"""
from __future__ import annotations

import textwrap

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from districtfr.cosim.plots import RUN_COLORS

__all__ = ["plot_heatmap", "plot_metric_curves", "plot_capability", "plot_site_pressures", "varying_axes"]


def _figure(size) -> Figure:
    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def varying_axes(df: pd.DataFrame, axes) -> list[str]:
    """The axes (columns) of ``df`` that take more than one value, in the given order."""
    return [a for a in axes if a in df.columns and df[a].nunique(dropna=False) > 1]


def _sorted_values(s: pd.Series) -> list:
    vals = list(pd.unique(s))
    try:
        return sorted(vals)
    except TypeError:
        return vals


def _label(v) -> str:
    if isinstance(v, str) and "/" in v:
        v = v.rsplit("/", 1)[-1]
    return f"{v:g}" if isinstance(v, float) else str(v)


def plot_heatmap(df: pd.DataFrame, metric: str, x: str, y: str, *, title: str | None = None) -> Figure:
    """``metric`` (mean over cases that share an (x, y) cell) as colours on the x × y grid, the value
    written in each cell; failed cases (no value) are left blank."""
    xs, ys = _sorted_values(df[x]), _sorted_values(df[y])
    grid = np.full((len(ys), len(xs)), np.nan)
    vals = pd.to_numeric(df[metric], errors="coerce") if metric in df.columns else pd.Series(np.nan, index=df.index)
    for (xv, yv), g in df.assign(_v=vals).groupby([x, y], dropna=False):
        grid[ys.index(yv), xs.index(xv)] = g["_v"].mean()
    fig = _figure((max(4.8, 1.6 + 0.9 * len(xs)), max(3.2, 1.4 + 0.55 * len(ys))))
    ax = fig.add_subplot()
    im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis")
    ax.set_xticks(range(len(xs)), [_label(v) for v in xs], rotation=30 if len(xs) > 6 else 0)
    ax.set_yticks(range(len(ys)), [_label(v) for v in ys])
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    finite = grid[np.isfinite(grid)]
    mid = float(np.mean([finite.min(), finite.max()])) if finite.size else 0.0
    for i in range(len(ys)):
        for j in range(len(xs)):
            if np.isfinite(grid[i, j]):
                ax.text(j, i, f"{grid[i, j]:.3g}", ha="center", va="center", fontsize=8,
                        color="white" if grid[i, j] < mid else "black")
    fig.colorbar(im, ax=ax, label=metric)
    ax.set_title(textwrap.fill(title or f"{metric} over {x} and {y}", 50), fontsize=10)
    return fig


def plot_metric_curves(df: pd.DataFrame, metric: str, x: str, by: str | None = None, *,
                       title: str | None = None) -> Figure:
    """``metric`` against axis ``x``, one curve per value of ``by`` (or one curve), markers at the cases."""
    fig = _figure((6.4, 4.0))
    ax = fig.add_subplot()
    groups = [(None, df)] if by is None else [(v, df[df[by] == v]) for v in _sorted_values(df[by])]
    for i, (v, g) in enumerate(groups):
        g = g.assign(_v=pd.to_numeric(g[metric], errors="coerce")).groupby(x, dropna=False)["_v"].mean()
        g = g.reindex(_sorted_values(pd.Series(g.index)))
        xv = list(g.index)
        numeric = all(isinstance(a, (int, float, np.number)) for a in xv)
        pos = xv if numeric else list(range(len(xv)))
        ax.plot(pos, g.to_numpy(), marker="o", color=RUN_COLORS[i % len(RUN_COLORS)],
                label=None if by is None else f"{by} = {_label(v)}")
        if not numeric:
            ax.set_xticks(pos, [_label(a) for a in xv])
    ax.set_xlabel(x)
    ax.set_ylabel(metric)
    ax.grid(alpha=0.3)
    if by is not None:
        ax.legend(fontsize=8, loc="best")
    ax.set_title(textwrap.fill(title or f"{metric} against {x}", 70), fontsize=10)
    return fig


def plot_capability(table: pd.DataFrame, *, title: str | None = None) -> Figure:
    """Regulation capacity [MW] against heat demand [% of nominal], one curve per formulation;
    an open marker where the capacity is the top of the searched bracket (at least that much), a
    down triangle at 0 where even the bracket's low end is infeasible (less than that)."""
    fig = _figure((6.4, 4.2))
    ax = fig.add_subplot()
    for i, (lab, g) in enumerate(table.groupby("formulation", sort=False)):
        g = g.sort_values("heat_level")
        c = RUN_COLORS[i % len(RUN_COLORS)]
        x = 100.0 * g["heat_level"].to_numpy(dtype=float)
        cap = g["capacity_mw"].to_numpy(dtype=float)
        ax.plot(x, cap, marker="o", color=c, label=lab)
        top = g["at_bracket_top"].to_numpy(dtype=bool)
        if top.any():
            ax.plot(x[top], cap[top], "o", mfc="white", mec=c, ms=9)
        open_ = ~g["resolved"].to_numpy(dtype=bool) if "resolved" in g else np.zeros(len(g), bool)
        if open_.any():   # an interrupted study: the bracket learnt so far
            ax.vlines(x[open_], g["bracket_lo_mw"].to_numpy(dtype=float)[open_],
                      g["bracket_hi_mw"].to_numpy(dtype=float)[open_], color=c, lw=6, alpha=0.3,
                      label=f"{lab}: not resolved, bracket so far")
        below = (cap <= 0) & ~open_
        if below.any():
            lo = float(g["bracket_hi_mw"].to_numpy(dtype=float)[below].max())
            ax.plot(x[below], cap[below], "v", color=c, ms=9, label=f"{lab}: below {lo:g} MW")
    ax.set_xlabel("heat demand Q_L1, Q_L2 [% of nominal]")
    ax.set_ylabel("regulation capacity [MW]")
    shown = table["capacity_mw"].to_numpy(dtype=float)
    if "resolved" in table:
        shown = np.where(table["resolved"].to_numpy(dtype=bool), shown, table["bracket_hi_mw"].to_numpy(dtype=float))
    top_mw = float(np.nanmax(shown, initial=0.0)) or 1.0
    # room for the triangles at 0 and for the legend above the curves
    ax.set_ylim(bottom=-0.06 * top_mw, top=1.55 * top_mw)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(textwrap.fill(title or "regulation capacity", 70), fontsize=10)
    return fig


def plot_site_pressures(trajs: dict, *, band_kpa, sites=("p1_kpa", "p2_kpa"), title: str | None = None,
                        hours: bool = True) -> Figure:
    """Runs side by side (label → trajectory): power y1 against its reference [MW], each site's
    pressure (``sites``: the recorded columns, the first solid, the next dashed, …) [kPa] with the
    band, and the inter-site heat flow y2 [MJ/s]."""
    styles = ("-", "--", ":", "-.")
    fig = _figure((9.0, 7.2))
    axs = fig.subplots(3, 1, sharex=True)
    scale = 3600.0 if hours else 1.0
    for i, (lab, tr) in enumerate(trajs.items()):
        c = RUN_COLORS[i % len(RUN_COLORS)]
        t = tr["t_s"].to_numpy(dtype=float) / scale
        if i == 0:
            axs[0].plot(t, tr["y1_ref_mw"], color="0.5", lw=0.8, label="reference")
        axs[0].plot(t, tr["y1_mw"], color=c, lw=0.7, label=lab)
        for j, site in enumerate(sites):
            axs[1].plot(t, tr[site].to_numpy(dtype=float), color=c, lw=0.7, ls=styles[j % len(styles)],
                        label=f"{lab}: {site.partition('_')[0]}")
        axs[2].plot(t, tr["y2_mjps"], color=c, lw=0.7, label=lab)
    lo, hi = band_kpa
    for v in (lo, hi):
        axs[1].axhline(v, color="k", lw=0.6, ls=":")
    axs[1].set_ylim(lo - 8, hi + 8)
    axs[0].set_ylabel("y1 [MW]")
    axs[1].set_ylabel("site pressure [kPa]")
    axs[2].set_ylabel("y2 [MJ/s]")
    axs[2].axhline(0.0, color="k", lw=0.6, ls=":")
    axs[2].set_xlabel("time [h]" if hours else "time [s]")
    for ax in axs:
        ax.grid(alpha=0.3)
    axs[0].legend(fontsize=7, loc="upper right", ncol=3)
    axs[1].legend(fontsize=7, loc="lower right", ncol=2)
    fig.suptitle(textwrap.fill(title or "site pressures", 90), fontsize=10)
    return fig
