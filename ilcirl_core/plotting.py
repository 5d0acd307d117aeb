"""Plotting primitives: the paper's 3-D trajectory-versus-batch view and metric curves.

matplotlib object API only (no pyplot, no global backend), so this is safe in threads and
headless. :mod:`ilcirl_core.figures` builds each stage's figures from these.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import matplotlib as mpl
import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

#: line styles cycled over a figure's groups, so that curves that coincide stay visible
STYLES = ("-", "--", ":", "-.")
#: curves of at most this many points get a marker on each (a single point is visible)
MARKED_POINTS = 30


def trajectory_3d(  # long: its numpydoc docstring
    traj: pd.DataFrame,
    var: str,
    *,
    label: str,
    episode_col: str = "batch",
    reference: np.ndarray | None = None,
    bounds: Sequence[float] | None = None,
    title: str = "",
    time_label: str = "time",
    max_lines: int = 60,
) -> Figure:
    """3-D view of one variable's trajectory against time against batch (Figs. 4-15).

    Parameters
    ----------
    traj
        Wide table with columns ``episode_col``, ``t`` and ``var``.
    var
        Column to plot.
    label
        Axis label of ``var`` (with its unit).
    episode_col
        Batch / episode column.
    reference
        Reference trajectory over the same time grid, drawn in black at every batch's front.
    bounds
        Constraint bounds drawn as planes' edges (finite values only), in the legend as
        "bound(s)"; a colour bar says which colour is which batch / episode.
    title
        Figure title.
    time_label
        Label of the time axis (with its unit).
    max_lines
        At most this many batches are drawn (evenly spaced, first and last included).
    """
    fig = Figure(figsize=(7.5, 5.2), layout="constrained")
    ax = fig.add_subplot(projection="3d")
    eps = np.sort(traj[episode_col].unique())
    if len(eps) > max_lines:
        eps = eps[np.unique(np.linspace(0, len(eps) - 1, max_lines).round().astype(int))]
    cmap = mpl.colormaps["viridis"]
    lo, hi = eps.min(), max(eps.max(), eps.min() + 1)
    for k in eps:
        sub = traj[traj[episode_col] == k].dropna(subset=[var])
        ax.plot(
            sub["t"].to_numpy(),
            np.full(len(sub), k),
            sub[var].to_numpy(),
            lw=0.9,
            color=cmap((k - lo) / (hi - lo)),
        )
    t_all = np.sort(traj["t"].unique())
    if reference is not None:
        ref = np.asarray(reference, float)
        n = min(len(ref), len(t_all))
        ax.plot(t_all[:n], np.full(n, eps.max()), ref[:n], "k--", lw=1.6, label="reference")
        ax.plot(t_all[:n], np.full(n, eps.min()), ref[:n], "k--", lw=0.8)
    finite = [b for b in (bounds or ()) if np.isfinite(b)]
    for i, b in enumerate(finite):
        ax.plot(
            [t_all[0], t_all[-1], t_all[-1], t_all[0], t_all[0]],
            [eps.min(), eps.min(), eps.max(), eps.max(), eps.min()],
            [b] * 5,
            "r:",
            lw=1.0,
            label=("bounds" if len(finite) > 1 else "bound") if i == 0 else None,
        )
    ax.set_xlabel(time_label)
    ax.set_ylabel(episode_col)
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))  # batches and episodes count
    ax.set_zlabel(label)
    ax.set_title(title or f"{label} over {episode_col}es")
    if reference is not None or finite:
        ax.legend(loc="upper left")
    bar = fig.colorbar(ScalarMappable(Normalize(lo, hi), cmap), ax=ax, shrink=0.5, pad=0.1)
    bar.set_label(episode_col)  # the lines' colour: which batch / episode
    bar.locator = MaxNLocator(integer=True)
    bar.update_ticks()
    ax.view_init(elev=24, azim=-60)
    return fig


def median_band(
    ax: Axes, g: pd.DataFrame, x: str, value: str, band_alpha: float = 0.25, **line: Any
) -> None:
    """``value``'s median over seeds against ``x`` as a line (``line``: its style), and with
    several seeds (a ``seed`` column) the interquartile range as a band of its colour."""
    stats = g.groupby(x)[value]
    med = stats.median()
    (drawn,) = ax.plot(med.index, med.to_numpy(), **line)
    if "seed" in g.columns and g["seed"].nunique() > 1:
        ax.fill_between(
            med.index,
            stats.quantile(0.25).to_numpy(),
            stats.quantile(0.75).to_numpy(),
            color=drawn.get_color(),
            alpha=band_alpha,
        )


def metric_curves(
    metrics: pd.DataFrame,
    metric: str,
    *,
    x: str = "batch",
    group: str = "mode",
    logy: bool = True,
    title: str = "",
    ylabel: str = "",
) -> Figure:
    """2-D curves of one metric against batch / episode, one line per group.

    With several seeds (a ``seed`` column) the line is the median and the band the
    interquartile range.
    """
    fig = Figure(figsize=(7.0, 4.2), layout="constrained")
    ax = fig.add_subplot()
    sub = metrics[metrics["metric"] == metric]
    for i, (name, g) in enumerate(sub.groupby(group, sort=False)):
        many = g[x].nunique() > MARKED_POINTS
        median_band(
            ax,
            g,
            x,
            "value",
            lw=1.5,
            ls=STYLES[i % len(STYLES)],
            marker=None if many else "o",
            ms=3,
            label=str(name),
        )
    if logy and (sub["value"] > 0).all():
        ax.set_yscale("log")
    ax.set_xlabel(x)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylabel(ylabel or metric)
    ax.set_title(title or f"{metric} per {x}")
    ax.grid(alpha=0.3)
    ax.legend()
    return fig
