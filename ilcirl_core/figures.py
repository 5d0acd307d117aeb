"""Each stage's figures (Figs. 4-16 of the paper), regenerated from its tables.

Functions return :class:`matplotlib.figure.Figure` objects (built with
:mod:`ilcirl_core.plotting`); the caller saves or logs them. Labels, units, references and
bounds come from the plant (:class:`ilcirl_core.plant.BatchPlant`).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from ilcirl_core.plant import BatchPlant
from ilcirl_core.plotting import MARKED_POINTS, STYLES, median_band, metric_curves, trajectory_3d

#: states of one unit share a panel of the nominal figure unless their peaks differ more
PANEL_RANGE_RATIO = 20.0
#: labels of the per-step records of the RL stages (one per input: ``<key>_<input>``)
STEP_LABELS = {
    "theta": "fusion weight θ",
    "a": "agent action a",
    "u": "applied input u",
    "u_ilc": "informer input u_ILC",
}
#: line style, marker and marker fill of each evaluation mode (coinciding curves stay visible)
EVAL_STYLES = {
    "fused": ("-", "o", "full"),
    "agent_alone": ("--", "s", "none"),
    "informer_alone": (":", "^", "full"),
}
#: x label of the per-episode curves of the compare stage
EPISODE_LABEL = "training episode"
#: x label of the evaluation curves: evaluation ``k`` follows ``k`` training episodes
EVALUATION_LABEL = "training episodes completed before the evaluation (0: before online training)"
#: names of the pretraining methods in the ``comparison`` table of the pretrain stage
PRETRAIN_METHODS = {"init": "initial policy", "ppo": "PPO (Algorithm 1)", "bc": "behaviour cloning"}


# ------------------------------------------------------------------- plant-aware helpers
def time_label(plant: BatchPlant) -> str:
    """The time axis label (``time (h)`` for a plant whose time unit is hours)."""
    unit = plant.units.get("time", "")
    return f"time ({unit})" if unit else "time"


def tracking_label(plant: BatchPlant) -> str:
    """``MSE of <tracked> (<unit>²)`` (a compound unit in parentheses: ``(g/L)²``)."""
    unit = plant.units.get(plant.tracked_state, "")
    if any(c in unit for c in "/ ·*"):
        unit = f"({unit})"
    return f"MSE of {plant.tracked_state}" + (f" ({unit}²)" if unit else "")


def state_bounds(plant: BatchPlant, name: str) -> tuple[float, float] | None:
    """The path-constraint bounds of state ``name`` if it is constrained directly."""
    path = plant.constraints
    if name not in path.names:
        return None
    r = path.names.index(name)
    return float(path.lb[r]), float(path.ub[r])


def _nominal(tables: dict[str, pd.DataFrame], var: str) -> np.ndarray | None:
    nominal = tables.get("nominal")
    return None if nominal is None or var not in nominal else nominal[var].to_numpy()


def _step_label(plant: BatchPlant, key: str, name: str) -> str:
    unit = "–" if key == "theta" else plant.units.get(name, "")
    return (
        f"{STEP_LABELS[key]} of {name} ({unit})" if plant.nu > 1 else f"{STEP_LABELS[key]} ({unit})"
    )


def _state_3d(
    traj: pd.DataFrame,
    tables: dict[str, pd.DataFrame],
    plant: BatchPlant,
    name: str,
    *,
    episode_col: str,
    title: str,
) -> Figure:
    return trajectory_3d(
        traj,
        name,
        label=plant.label(name),
        episode_col=episode_col,
        reference=_nominal(tables, name),
        bounds=state_bounds(plant, name),
        title=title,
        time_label=time_label(plant),
    )


def _records_3d(
    traj: pd.DataFrame,
    tables: dict[str, pd.DataFrame],
    plant: BatchPlant,
    key: str,
    *,
    prefix: str,
    title: str,
    reference: bool = True,
) -> dict[str, Figure]:
    """One 3-D view per input of the per-step record ``key`` (``u``, ``a``, ``theta``)."""
    figs = {}
    for name in plant.input_names:
        suffix = f"_{name}" if plant.nu > 1 else ""
        figs[f"{prefix}{suffix}_3d"] = trajectory_3d(
            traj,
            f"{key}_{name}",
            label=_step_label(plant, key, name),
            episode_col="episode",
            reference=_nominal(tables, name) if reference else None,
            title=title + (f" ({name})" if plant.nu > 1 else ""),
            time_label=time_label(plant),
        )
    return figs


# ------------------------------------------------------------------------- stage figures
def nominal_figure(trajectory: pd.DataFrame, plant: BatchPlant) -> Figure:
    """The RTO's nominal trajectory: one panel per state unit, and the inputs (Eq. 56).

    States of one unit share a panel unless their peaks differ by more than
    :data:`PANEL_RANGE_RATIO` (then the smaller one gets its own panel, or it would be a flat
    line at zero).
    """
    peaks = {n: float(np.nanmax(np.abs(trajectory[n].to_numpy(float)))) for n in plant.state_names}
    panels: list[tuple[str, list[str]]] = []  # (unit, states)
    for name in plant.state_names:
        unit = plant.units.get(name, "")
        for p_unit, names in panels:
            lo, hi = sorted((peaks[name], peaks[names[0]]))
            if p_unit == unit and hi <= PANEL_RANGE_RATIO * lo:
                names.append(name)
                break
        else:
            panels.append((unit, [name]))
    fig = Figure(figsize=(8, 2.2 * (len(panels) + plant.nu)), layout="constrained")
    axes = fig.subplots(len(panels) + plant.nu, 1, sharex=True, squeeze=False)[:, 0]
    for ax, (unit, names) in zip(axes, panels, strict=False):
        for name in names:
            ax.plot(trajectory["t"], trajectory[name], label=name)
        ax.set_ylabel(unit)
    for ax, name in zip(axes[len(panels) :], plant.input_names, strict=True):
        ax.step(trajectory["t"], trajectory[name], where="post", label=name)
        ax.set_ylabel(plant.units.get(name, ""))
    for ax in axes:
        ax.legend(loc="best")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel(time_label(plant))
    fig.suptitle("RTO nominal trajectory (Eq. 56)")
    return fig


def ilc_study_figures(
    tables: dict[str, pd.DataFrame], plant: BatchPlant, *, mode: str = "hierarchical"
) -> dict[str, Figure]:
    """Figs. 4-8 (the informer's states and inputs over batches) and the convergence curves.

    ``tables`` are the ``ilc_study`` stage's tables (``trajectories``, ``metrics``) and
    ``nominal``, the RTO trajectory drawn as the reference.
    """
    traj = tables["trajectories"]
    sub = traj[traj["mode"] == mode]
    figs: dict[str, Figure] = {}
    for var in (*plant.state_names, *plant.input_names):
        figs[f"ilc_{var}_3d"] = _state_3d(
            sub,
            tables,
            plant,
            var,
            episode_col="batch",
            title=f"KF-ILC ({mode}): {plant.labels.get(var, var)} over batches",
        )
    figs["ilc_mse_tracked"] = metric_curves(
        tables["metrics"],
        "mse_tracked",
        title=f"{tracking_label(plant).split(' (')[0]} against the nominal trajectory",
        ylabel=tracking_label(plant),
    )
    figs["ilc_cost"] = metric_curves(
        tables["metrics"],
        "econ_cost",
        logy=False,
        title="economic cost (Eq. 57) per batch",
        ylabel="cost",
    )
    return figs


def pretrain_figures(tables: dict[str, pd.DataFrame], plant: BatchPlant) -> dict[str, Figure]:
    """Figs. 9-10 (the tracked state and the agent's action during Algorithm 1) and the
    imitation curves."""
    figs: dict[str, Figure] = {}
    traj = tables.get("trajectories")
    tr = plant.tracked_state
    if traj is not None and len(traj):
        figs[f"pretrain_{tr}_3d"] = _state_3d(
            traj,
            tables,
            plant,
            tr,
            episode_col="episode",
            title=f"offline pretraining (Algorithm 1): {tr} over episodes",
        )
        figs |= _records_3d(
            traj,
            tables,
            plant,
            "a",
            prefix="pretrain_action",
            title="offline pretraining: agent action over episodes (reference: nominal input)",
        )
    curve = tables.get("ppo_curve")
    if curve is not None and "imitation_mean" in curve:
        figs["pretrain_imitation"] = _imitation_figure(
            curve, tables.get("bc_curve"), tables.get("comparison"), plant
        )
    return figs


def _imitation_figure(
    ppo_curve: pd.DataFrame,
    bc_curve: pd.DataFrame | None,
    comparison: pd.DataFrame | None,
    plant: BatchPlant,
) -> Figure:
    """Algorithm 1's imitation error per episode, and behaviour cloning's per epoch.

    The left panel holds one quantity, the mean over steps of ``Σ_i |a_i - u_ILC,i| /
    scale_i``: over Algorithm 1's (stochastic) training episodes, and the deterministic
    held-out error of each agent of the ``comparison`` table. Behaviour cloning's curve is
    its training RMSE (the policy mean against ``u_ILC`` on the fitted pairs), another
    quantity, so it has an axis of its own on the right.
    """
    bc = bc_curve if bc_curve is not None and "rmse_input" in bc_curve else None
    fig = Figure(figsize=(10.0 if bc is not None else 7.0, 4.2), layout="constrained")
    axes = fig.subplots(1, 1 if bc is None else 2, squeeze=False)[0]
    ax = axes[0]
    ax.plot(
        np.arange(1, len(ppo_curve) + 1),
        ppo_curve["imitation_mean"],
        color="C0",
        marker="o" if len(ppo_curve) <= MARKED_POINTS else None,
        ms=3,
        label=f"{PRETRAIN_METHODS['ppo']}, training episodes",
    )
    if comparison is not None and "imitation_mae" in comparison:
        # the initial policy's error is close to PPO's: a line style of its own
        styles = {"init": ("0.4", "-."), "ppo": ("C0", ":"), "bc": ("C1", ":")}
        for i, row in enumerate(comparison.to_dict("records")):
            colour, ls = styles.get(str(row["method"]), (f"C{i + 2}", ":"))
            ax.axhline(
                float(row["imitation_mae"]),
                color=colour,
                ls=ls,
                label=f"held-out: {PRETRAIN_METHODS.get(str(row['method']), row['method'])}",
            )
    one_unit = plant.nu == 1 and plant.input_scale is None
    unit = plant.units.get(plant.input_names[0], "") if plant.nu == 1 else ""
    ax.set_xlabel("Algorithm 1 episode")
    ax.set_ylabel(f"mean |a − u_ILC| ({unit if one_unit and unit else 'input scale'})")
    ax.set_title("Algorithm 1 episodes, and each agent on held-out batches")
    if bc is not None:
        ax_bc = axes[1]
        ax_bc.plot(bc["epoch"], bc["rmse_input"], color="C1")
        ax_bc.set_xlabel("behaviour cloning epoch")
        # raw actions span [-1, 1]: the RMSE is scaled back by the inputs' half-range
        ax_bc.set_ylabel(f"BC training RMSE of a vs u_ILC ({unit or 'input units'})")
        ax_bc.set_title("behaviour cloning: training RMSE per epoch")
    for a in axes:
        a.xaxis.set_major_locator(MaxNLocator(integer=True))
        a.set_yscale("log")
        a.grid(alpha=0.3)
    ax.legend(fontsize="small")
    fig.suptitle("imitation error during pretraining")
    return fig


def _first_seed(traj: pd.DataFrame, method: str | None = None) -> pd.DataFrame:
    sub = traj if method is None else traj[traj["method"] == method]
    return sub[sub["seed"] == sub["seed"].min()]


def online_figures(tables: dict[str, pd.DataFrame], plant: BatchPlant) -> dict[str, Figure]:
    """Figs. 11-13 (θ, the applied input and the tracked state during online fusion
    training), first seed."""
    traj = tables.get("trajectories")
    if traj is None or not len(traj):
        return {}
    first = _first_seed(traj)
    label = "online IL-CIRL"
    figs = _records_3d(
        first, tables, plant, "theta", prefix="online_theta", title=f"{label}: θ (Eq. 44)",
        reference=False,
    )  # fmt: skip
    figs |= _records_3d(
        first, tables, plant, "u", prefix="online_action", title=f"{label}: applied input (Eq. 43)"
    )
    tr = plant.tracked_state
    figs[f"online_{tr}_3d"] = _state_3d(
        first,
        tables,
        plant,
        tr,
        episode_col="episode",
        title=f"{label}: {plant.labels.get(tr, tr)}",
    )
    return figs


def baseline_figures(tables: dict[str, pd.DataFrame], plant: BatchPlant) -> dict[str, Figure]:
    """Figs. 14-15 (the applied input and the tracked state of plain PPO), first seed."""
    traj = tables.get("trajectories")
    if traj is None or not len(traj):
        return {}
    first = _first_seed(traj, "ppo")
    figs = _records_3d(first, tables, plant, "u", prefix="ppo_action", title="plain PPO: input")
    tr = plant.tracked_state
    figs[f"ppo_{tr}_3d"] = _state_3d(
        first,
        tables,
        plant,
        tr,
        episode_col="episode",
        title=f"plain PPO: {plant.labels.get(tr, tr)}",
    )
    return figs


def comparison_figures(
    episodes: pd.DataFrame, evaluation: pd.DataFrame | None, plant: BatchPlant
) -> dict[str, Figure]:
    """Fig. 16 (tracking MSE: IL-CIRL vs PPO vs informer alone) and θ per episode.

    ``episodes`` is long-by-method (``method, seed, episode, mse_tracked, theta_mean, …``);
    lines are medians over seeds with interquartile bands.
    """
    long = _long_episode_metrics(episodes)
    ylabel = tracking_label(plant)
    pr = plant.product_state
    pr_label = plant.label(pr)
    figs = {
        "mse_comparison": metric_curves(
            long,
            "mse_tracked",
            x="episode",
            group="method",
            title=f"{ylabel.split(' (')[0]} against the reference (Fig. 16), median and IQR",
            ylabel=ylabel,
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
    if "product_final" in episodes:
        figs["product_comparison"] = metric_curves(
            long,
            "product_final",
            x="episode",
            group="method",
            logy=False,
            title=f"{plant.labels.get(pr, pr)} at the batch end per episode, median and IQR",
            ylabel=f"{pr_label} at T_f",
        )
    for fig in figs.values():
        fig.axes[0].set_xlabel(EPISODE_LABEL)
    if evaluation is not None and len(evaluation) and "mse_tracked" in evaluation:
        figs["evaluation_mse"] = _evaluation_figure(evaluation, ylabel)
    return figs


def _long_episode_metrics(episodes: pd.DataFrame) -> pd.DataFrame:
    """The per-episode metrics of every method as long ``(method, seed, episode, metric,
    value)`` rows."""
    long = episodes.melt(
        id_vars=["method", "seed", "episode"],
        value_vars=[c for c in ("mse_tracked", "mse_state", "theta_mean") if c in episodes],
        var_name="metric",
        value_name="value",
    )
    if "product_final" in episodes:
        long = pd.concat(
            [
                long,
                episodes[["method", "seed", "episode", "product_final"]].melt(
                    id_vars=["method", "seed", "episode"], var_name="metric", value_name="value"
                ),
            ],
            ignore_index=True,
        )
    return long


def _evaluation_figure(evaluation: pd.DataFrame, ylabel: str) -> Figure:
    """The tracking MSE of the deterministic evaluation episodes, per method and mode.

    Colour marks the method, line style and marker the mode (:data:`EVAL_STYLES`); a mode
    whose series is the same for every method (the informer alone on the same batches) is
    drawn once. Lines are medians over seeds with interquartile bands.
    """
    fig = Figure(figsize=(7.0, 4.2), layout="constrained")
    ax = fig.add_subplot()
    methods = list(pd.unique(evaluation["method"]))
    colours = {m: f"C{i}" for i, m in enumerate(methods)}
    modes = [m for m in EVAL_STYLES if m in set(evaluation["mode"])]
    modes += [m for m in pd.unique(evaluation["mode"]) if m not in EVAL_STYLES]
    for i, mode in enumerate(modes):
        g = evaluation[evaluation["mode"] == mode]
        style = EVAL_STYLES.get(str(mode), (STYLES[i % len(STYLES)], "D", "full"))
        name = str(mode).replace("_", " ")
        if _same_for_all_methods(g):
            shared = f"{name} (same for {', '.join(map(str, g['method'].unique()))})"
            first = g[g["method"] == g["method"].iloc[0]]
            _evaluation_line(ax, first, shared, f"C{len(methods)}", style)
            continue
        for method, gm in g.groupby("method", sort=False):
            _evaluation_line(ax, gm, f"{method}, {name}", colours[method], style)
    if (evaluation["mse_tracked"] > 0).all():
        ax.set_yscale("log")
    ax.set_xlabel(EVALUATION_LABEL)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylabel(ylabel)
    ax.set_title(f"deterministic evaluation episodes: {ylabel.split(' (')[0]}")
    ax.grid(alpha=0.3)
    ax.legend()
    return fig


def _same_for_all_methods(g: pd.DataFrame) -> bool:
    """Whether two or more methods have the same ``mse_tracked`` at every seed and episode."""
    wide = g.pivot_table(
        index=["seed", "train_episode"], columns="method", values="mse_tracked", dropna=False
    ).to_numpy(float)
    return (
        wide.shape[1] > 1
        and bool(np.isfinite(wide).all())
        and bool(np.allclose(wide, wide[:, :1], rtol=1e-9, atol=0.0))
    )


def _evaluation_line(
    ax: Axes, g: pd.DataFrame, label: str, colour: str, style: tuple[str, str, str]
) -> None:
    """One median line (and IQR band over seeds) of ``mse_tracked`` against the episode."""
    ls, marker, fill = style
    median_band(
        ax,
        g,
        "train_episode",
        "mse_tracked",
        band_alpha=0.15,
        color=colour,
        ls=ls,
        lw=1.5,
        alpha=0.8,
        marker=marker,
        ms=4 if fill == "full" else 7,  # a hollow marker around a filled one
        fillstyle=fill,
        markevery=max(1, g["train_episode"].nunique() // MARKED_POINTS),
        label=label,
    )


def exploration_figure(per_seed: pd.DataFrame, plant: BatchPlant) -> Figure:
    """Training-time and agent-alone error against the initial policy log-std.

    ``per_seed`` has ``log_std_init``, ``seed``, ``train_mse_tracked_last_100`` and
    ``eval_agent_alone_mse_tracked_end`` (and optionally the informer's evaluation error).
    """
    fig = Figure(figsize=(7.0, 4.2), layout="constrained")
    ax = fig.add_subplot()
    series = [
        ("train_mse_tracked_last_100", "training (stochastic), last 100 episodes"),
        ("eval_agent_alone_mse_tracked_end", "agent alone (deterministic), end of training"),
        ("eval_informer_alone_mse_tracked_end", "informer alone, same batches"),
    ]
    for col, label in series:
        if col not in per_seed:
            continue
        g = per_seed.groupby("log_std_init")[col]
        med = g.median()
        ax.plot(med.index, med.to_numpy(), "o-", label=label)
        ax.fill_between(med.index, g.min().to_numpy(), g.max().to_numpy(), alpha=0.2)
    ax.set_yscale("log")
    ax.set_xlabel("initial policy log-std (raw action units)")
    ax.set_ylabel(tracking_label(plant))
    ax.set_title("exploration after pretraining: median and range over seeds")
    ax.grid(alpha=0.3)
    ax.legend()
    return fig
