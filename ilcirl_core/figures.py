"""Figures of the paper, regenerated from stage tables (matplotlib object API, no pyplot).

Functions return :class:`matplotlib.figure.Figure` objects; the caller saves or logs them.
No global backend is touched, so this is safe in threads and headless.
"""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib as mpl
import numpy as np
import pandas as pd
from matplotlib.figure import Figure

LABELS = {
    "C_A": ("C_A", "mol/L"),
    "C_B": ("C_B", "mol/L"),
    "T": ("reactor temperature T", "K"),
    "T_J": ("jacket temperature T_J", "K"),
    "F": ("cooling-water flow F", "L/s"),
    "theta": ("fusion weight θ", "–"),
    "a": ("agent action a", "L/s"),
    "u": ("applied cooling-water flow u", "L/s"),
    "u_ilc": ("informer flow u_ILC", "L/s"),
}


def trajectory_3d(
    traj: pd.DataFrame,
    var: str,
    *,
    episode_col: str = "batch",
    reference: np.ndarray | None = None,
    bounds: Sequence[float] | None = None,
    title: str = "",
    max_lines: int = 60,
) -> Figure:
    """3-D view of one variable's trajectory against time against batch (Figs. 4-15).

    Parameters
    ----------
    traj
        Wide table with columns ``episode_col``, ``t`` (h) and ``var``.
    var
        Column to plot.
    episode_col
        Batch / episode column.
    reference
        Reference trajectory over the same time grid, drawn in black at every batch's front.
    bounds
        Constraint bounds drawn as planes' edges (lower, upper).
    title
        Figure title.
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
        t_min = sub["t"].to_numpy() * 60.0
        ax.plot(
            t_min,
            np.full(len(sub), k),
            sub[var].to_numpy(),
            lw=0.9,
            color=cmap((k - lo) / (hi - lo)),
        )
    t_all = np.sort(traj["t"].unique()) * 60.0
    if reference is not None:
        ref = np.asarray(reference, float)
        n = min(len(ref), len(t_all))
        ax.plot(t_all[:n], np.full(n, eps.max()), ref[:n], "k--", lw=1.6, label="reference")
        ax.plot(t_all[:n], np.full(n, eps.min()), ref[:n], "k--", lw=0.8)
    if bounds is not None:
        for b in bounds:
            ax.plot(
                [t_all[0], t_all[-1], t_all[-1], t_all[0], t_all[0]],
                [eps.min(), eps.min(), eps.max(), eps.max(), eps.min()],
                [b] * 5,
                "r:",
                lw=1.0,
            )
    name, unit = LABELS.get(var, (var, ""))
    ax.set_xlabel("time (min)")
    ax.set_ylabel(episode_col)
    ax.set_zlabel(f"{name} ({unit})" if unit else name)
    ax.set_title(title or f"{name} over {episode_col}es")
    if reference is not None:
        ax.legend(loc="upper left")
    ax.view_init(elev=24, azim=-60)
    return fig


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
    for name, g in sub.groupby(group, sort=False):
        stats = g.groupby(x)["value"]
        med = stats.median()
        ax.plot(med.index, med.to_numpy(), lw=1.5, label=str(name))
        if "seed" in g.columns and g["seed"].nunique() > 1:
            ax.fill_between(
                med.index,
                stats.quantile(0.25).to_numpy(),
                stats.quantile(0.75).to_numpy(),
                alpha=0.25,
            )
    if logy and (sub["value"] > 0).all():
        ax.set_yscale("log")
    ax.set_xlabel(x)
    ax.set_ylabel(ylabel or metric)
    ax.set_title(title or f"{metric} per {x}")
    ax.grid(alpha=0.3)
    ax.legend()
    return fig


def ilc_study_figures(
    tables: dict[str, pd.DataFrame],
    *,
    T_bounds: Sequence[float] = (298, 378),
    mode: str = "hierarchical",
) -> dict[str, Figure]:
    """Figs. 4-8 (the informer's states and flow over batches) and the convergence curves.

    ``tables`` are the ``ilc_study`` stage's tables (``trajectories``, ``metrics`` and
    ``nominal``, the RTO trajectory drawn as the reference).
    """
    traj = tables["trajectories"]
    sub = traj[traj["mode"] == mode]
    nominal = tables.get("nominal")
    figs: dict[str, Figure] = {}
    for var in ("C_A", "C_B", "T", "T_J", "F"):
        ref = None if nominal is None else nominal[var].to_numpy()
        figs[f"ilc_{var}_3d"] = trajectory_3d(
            sub,
            var,
            reference=ref,
            bounds=T_bounds if var == "T" else None,
            title=f"KF-ILC ({mode}): {LABELS[var][0]} over batches",
        )
    figs["ilc_mse_T"] = metric_curves(
        tables["metrics"],
        "mse_T",
        title="MSE of T against the nominal trajectory",
        ylabel="MSE of T (K²)",
    )
    figs["ilc_cost"] = metric_curves(
        tables["metrics"],
        "cost",
        logy=False,
        title="economic cost (Eq. 57) per batch",
        ylabel="cost",
    )
    return figs


def _nominal(tables: dict[str, pd.DataFrame], var: str) -> np.ndarray | None:
    nominal = tables.get("nominal")
    return None if nominal is None or var not in nominal else nominal[var].to_numpy()


def pretrain_figures(tables: dict[str, pd.DataFrame]) -> dict[str, Figure]:
    """Figs. 9-10 (T and the agent's action during Algorithm 1) and the imitation curves."""
    figs: dict[str, Figure] = {}
    traj = tables.get("trajectories")
    if traj is not None and len(traj):
        figs["pretrain_T_3d"] = trajectory_3d(
            traj,
            "T",
            episode_col="episode",
            reference=_nominal(tables, "T"),
            title="offline pretraining (Algorithm 1): T over episodes",
        )
        figs["pretrain_action_3d"] = trajectory_3d(
            traj,
            "a",
            episode_col="episode",
            reference=_nominal(tables, "F"),
            title="offline pretraining: agent action over episodes (reference: nominal flow)",
        )
    curve = tables.get("ppo_curve")
    if curve is not None and "imitation_mean" in curve:
        fig = Figure(figsize=(7.0, 4.2), layout="constrained")
        ax = fig.add_subplot()
        ax.plot(np.arange(1, len(curve) + 1), curve["imitation_mean"], label="PPO (Algorithm 1)")
        bc = tables.get("bc_curve")
        if bc is not None and "rmse_flow" in bc:
            ax.axhline(
                float(bc["rmse_flow"].iloc[-1]),
                color="C1",
                ls="--",
                label="behaviour cloning (final RMSE)",
            )
        ax.set_xlabel("episode")
        ax.set_ylabel("mean |a − u_ILC| (L/s)")
        ax.set_yscale("log")
        ax.set_title("imitation error during pretraining")
        ax.grid(alpha=0.3)
        ax.legend()
        figs["pretrain_imitation"] = fig
    return figs


def _flow_and_T_3d(
    traj: pd.DataFrame,
    tables: dict[str, pd.DataFrame],
    prefix: str,
    label: str,
    T_bounds: Sequence[float],
) -> dict[str, Figure]:
    """The applied flow and T over episodes (Figs. 12-15), against the nominal trajectory."""
    return {
        f"{prefix}_action_3d": trajectory_3d(
            traj,
            "u",
            episode_col="episode",
            reference=_nominal(tables, "F"),
            title=f"{label}: applied flow u over episodes",
        ),
        f"{prefix}_T_3d": trajectory_3d(
            traj,
            "T",
            episode_col="episode",
            reference=_nominal(tables, "T"),
            bounds=T_bounds,
            title=f"{label}: reactor temperature T",
        ),
    }


def online_figures(
    tables: dict[str, pd.DataFrame], *, T_bounds: Sequence[float] = (298, 378)
) -> dict[str, Figure]:
    """Figs. 11-13 (θ, the action and T during online fusion training), first seed."""
    traj = tables.get("trajectories")
    if traj is None or not len(traj):
        return {}
    first = traj[traj["seed"] == traj["seed"].min()]
    figs = {
        "online_theta_3d": trajectory_3d(
            first, "theta", episode_col="episode", title="online IL-CIRL: fusion weight θ (Eq. 44)"
        )
    }
    return figs | _flow_and_T_3d(first, tables, "online", "online IL-CIRL (Eq. 43)", T_bounds)


def baseline_figures(
    tables: dict[str, pd.DataFrame], *, T_bounds: Sequence[float] = (298, 378)
) -> dict[str, Figure]:
    """Figs. 14-15 (the action and T of plain PPO), first seed."""
    traj = tables.get("trajectories")
    if traj is None or not len(traj):
        return {}
    first = traj[(traj["seed"] == traj["seed"].min()) & (traj["method"] == "ppo")]
    return _flow_and_T_3d(first, tables, "ppo", "plain PPO", T_bounds)


def comparison_figures(
    episodes: pd.DataFrame, evaluation: pd.DataFrame | None = None
) -> dict[str, Figure]:
    """Fig. 16 (MSE of T: IL-CIRL vs PPO vs informer alone) and θ per episode.

    ``episodes`` is long-by-method (``method, seed, episode, mse_T, theta_mean, …``); lines
    are medians over seeds with interquartile bands.
    """
    long = episodes.melt(
        id_vars=["method", "seed", "episode"],
        value_vars=[c for c in ("mse_T", "mse_state", "theta_mean", "violations") if c in episodes],
        var_name="metric",
        value_name="value",
    )
    figs = {
        "mse_T_comparison": metric_curves(
            long,
            "mse_T",
            x="episode",
            group="method",
            title="MSE of T against the reference (Fig. 16), median and IQR over seeds",
            ylabel="MSE of T (K²)",
        ),
        "theta_per_episode": metric_curves(
            long[long["method"] == "ilcirl"],
            "theta_mean",
            x="episode",
            group="method",
            logy=False,
            title="mean fusion weight θ per episode",
            ylabel="θ",
        ),
    }
    if evaluation is not None and len(evaluation):
        ev = evaluation.rename(columns={"train_episode": "episode"})
        if "mode" in ev and "mse_T" in ev:
            ev_long = ev.melt(
                id_vars=[c for c in ("method", "seed", "episode", "mode") if c in ev],
                value_vars=["mse_T"],
                var_name="metric",
                value_name="value",
            )
            ev_long["group"] = (
                ev_long.get("method", "") + "/" + ev_long["mode"]
                if "method" in ev_long
                else ev_long["mode"]
            )
            figs["evaluation_mse_T"] = metric_curves(
                ev_long,
                "mse_T",
                x="episode",
                group="group",
                title="deterministic evaluation episodes: MSE of T",
                ylabel="MSE of T (K²)",
            )
    return figs


def exploration_figure(per_seed: pd.DataFrame) -> Figure:
    """Issue 7.2: training-time and agent-alone error against the initial policy log-std.

    ``per_seed`` has ``log_std_init``, ``seed``, ``train_mse_T_last_100`` and
    ``eval_agent_alone_mse_T_end`` (and optionally the informer's evaluation error).
    """
    fig = Figure(figsize=(7.0, 4.2), layout="constrained")
    ax = fig.add_subplot()
    series = [
        ("train_mse_T_last_100", "training (stochastic), last 100 episodes"),
        ("eval_agent_alone_mse_T_end", "agent alone (deterministic), end of training"),
        ("eval_informer_alone_mse_T_end", "informer alone, same batches"),
    ]
    for col, label in series:
        if col not in per_seed:
            continue
        g = per_seed.groupby("log_std_init")[col]
        med = g.median()
        ax.plot(med.index, med.to_numpy(), "o-", label=label)
        ax.fill_between(med.index, g.min().to_numpy(), g.max().to_numpy(), alpha=0.2)
    ax.set_yscale("log")
    ax.set_xlabel("initial policy log-std (raw action units; flow std = 5·e^x L/s)")
    ax.set_ylabel("MSE of T (K²)")
    ax.set_title("exploration after pretraining: median and range over seeds")
    ax.grid(alpha=0.3)
    ax.legend()
    return fig
