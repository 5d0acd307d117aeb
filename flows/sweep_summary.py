"""The sweep's analysis, pure pandas: per-seed rows of a branch, statistics over seeds.

No Prefect, no MLflow, no files: :mod:`flows.sweep` feeds it the stored tables of each
branch and writes what it returns.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

import pandas as pd

from ilcirl_core.metrics import summarize_over_seeds

if TYPE_CHECKING:
    from matplotlib.figure import Figure

#: metric names of the summary table (as in the ``compare`` stage's comparison table)
SUMMARY_METRICS = (
    "mse_tracked",
    "mse_state",
    "product_final",
    "econ_cost",
    "violations",
    "theta_mean",
    "fallbacks",
)
_ILC_METRICS = ("mse_tracked", "econ_cost", "product_final", "violations", "fallbacks")
_EVAL_METRICS = ("mse_tracked", "econ_cost", "product_final", "violations", "fallbacks")


def summarize(rows: pd.DataFrame) -> pd.DataFrame:
    """Median, interquartile range, min and max over seeds, per scenario, method, metric.

    ``rows`` is long: ``scenario, seed, method, metric, window, value`` (one value per seed).
    """
    return summarize_over_seeds(rows, ["scenario", "method", "metric", "window"])


def _evaluation_rows(evaluation: pd.DataFrame) -> list[pd.DataFrame]:
    """The last deterministic evaluation of each method and mode, one row per metric."""
    last = evaluation[evaluation["train_episode"] == evaluation["train_episode"].max()]
    by = ["method", "mode"] if "method" in last else ["mode"]
    parts = []
    for keys, g in last.groupby(by):
        method, mode = keys if len(by) == 2 else ("", keys[0])
        for metric in _EVAL_METRICS:
            if metric in g:
                parts.append(
                    pd.DataFrame(
                        {
                            "method": [f"{method}/eval_{mode}"],
                            "metric": [metric],
                            "window": ["final_eval"],
                            "value": [float(g[metric].mean())],
                        }
                    )
                )
    return parts


def _ilc_rows(metrics: pd.DataFrame) -> pd.DataFrame:
    """The ILC study's converged batches (the last ``min(10, n/2)``), mean per mode."""
    nb = int(metrics["batch"].max()) + 1
    tail = metrics[metrics["batch"] >= nb - max(1, min(10, nb // 2))]
    agg = tail.groupby(["mode", "metric"])["value"].mean().reset_index()
    agg = agg[agg["metric"].isin(_ILC_METRICS)]
    return pd.DataFrame(
        {
            "method": "ilc_" + agg["mode"],
            "metric": agg["metric"],
            "window": "converged",
            "value": agg["value"],
        }
    )


def _pair(agent: pd.DataFrame, informer: pd.DataFrame) -> dict[str, float]:
    """The agent alone against the informer alone on the same batches."""
    a_mse, i_mse = float(agent["mse_tracked"].mean()), float(informer["mse_tracked"].mean())
    a_cost, i_cost = float(agent["econ_cost"].mean()), float(informer["econ_cost"].mean())
    count = {c: c if c in agent else f"{c}_sum" for c in ("violations", "fallbacks")}
    return {
        "mse_agent": a_mse,
        "mse_informer": i_mse,
        "mse_ratio": a_mse / i_mse if i_mse > 0 else float("nan"),
        "cost_agent": a_cost,
        "cost_informer": i_cost,
        "cost_excess_pct": 100.0 * (a_cost / i_cost - 1.0),
        "violations": float(agent[count["violations"]].sum()),
        "fallbacks": float(agent[count["fallbacks"]].sum()),
    }


def handover_rows(online: Mapping[str, pd.DataFrame], method: str = "ilcirl") -> pd.DataFrame:
    """The hand-over of one seed: the agent alone against the informer alone on the same
    batches, long (``method, metric, window, value``).

    ``method`` is ``handover_<agent>_<batches>``: agent ``stored`` (the promoted one, what
    the controllers load) or ``last`` (after the K-th episode); batches ``fresh`` (the
    held-out evaluation batches, a fresh informer) or ``continuation`` (the training
    stream's next batches, the filter as training left it). Metrics: ``mse_agent``,
    ``mse_informer``, ``mse_ratio``, ``cost_agent``, ``cost_informer``,
    ``cost_excess_pct`` (Eq. 57, agent over informer), ``violations``, ``fallbacks``
    (sums), and ``promoted_episode``. Window ``final``.
    """
    ev = online["evaluation"]
    ev = ev[ev["method"] == method]
    if ev.empty:
        return pd.DataFrame(columns=["method", "metric", "window", "value"])
    promoted = online["promotion"]
    stored_at = int(promoted[promoted["method"] == method]["episode"].iloc[0])
    last_at = int(ev["train_episode"].max())
    pairs: dict[str, dict[str, float]] = {}
    for name, at in (("stored", stored_at), ("last", last_at)):
        point = ev[ev["train_episode"] == at]
        pairs[f"{name}_fresh"] = _pair(
            point[point["mode"] == "agent_alone"], point[point["mode"] == "informer_alone"]
        )
    cont = online.get("continuation")
    if cont is not None and len(cont):
        cont = cont[cont["method"] == method]
        informer = cont[cont["mode"] == "informer_alone"]
        stored = cont[cont["mode"] == "agent_alone"]
        last = cont[cont["mode"] == "last_agent_alone"]
        pairs["stored_continuation"] = _pair(stored, informer)
        pairs["last_continuation"] = _pair(last if len(last) else stored, informer)
    rows = [
        {"method": f"handover_{k}", "metric": m, "window": "final", "value": v}
        for k, d in pairs.items()
        for m, v in d.items()
    ]
    rows.append(
        {
            "method": "handover_stored_fresh",
            "metric": "promoted_episode",
            "window": "final",
            "value": float(stored_at),
        }
    )
    return pd.DataFrame(rows)


def _training_ratio_rows(comp: pd.DataFrame) -> list[pd.DataFrame]:
    """Training-time tracking MSE of IL-CIRL over the informer alone on the same training
    batches, per comparison window."""
    mse = comp[comp["metric"] == "mse_tracked"].set_index(["method", "window"])["mean"]
    out = []
    for window in sorted({w for _, w in mse.index}):
        if ("ilcirl", window) in mse and ("informer", window) in mse:
            ratio = float(mse["ilcirl", window] / mse["informer", window])
            out.append(
                pd.DataFrame(
                    {
                        "method": ["handover_training"],
                        "metric": ["mse_ratio"],
                        "window": [window],
                        "value": [ratio],
                    }
                )
            )
    return out


def branch_rows(
    scenario: str,
    seed: int,
    compare: Mapping[str, pd.DataFrame],
    ilc: Mapping[str, pd.DataFrame],
    online: Mapping[str, pd.DataFrame] | None = None,
) -> pd.DataFrame:
    """The per-seed values of one branch, long (``scenario, seed, method, metric, window,
    value``): the comparison windows of stages 5-6, the last evaluation, the ILC study's
    converged batches and, given the online stage's tables, the hand-over
    (:func:`handover_rows`, :func:`_training_ratio_rows`)."""
    comp = compare["comparison"]
    comp = comp[comp["metric"].isin(SUMMARY_METRICS)]
    parts = [
        pd.DataFrame(
            {
                "method": comp["method"],
                "metric": comp["metric"],
                "window": comp["window"],
                "value": comp["mean"],
            }
        )
    ]
    if "evaluation" in compare and len(compare["evaluation"]):
        parts += _evaluation_rows(compare["evaluation"])
    parts.append(_ilc_rows(ilc["metrics"]))
    parts += _training_ratio_rows(compare["comparison"])
    if online is not None and "promotion" in online:
        parts.append(handover_rows(online))
    df = pd.concat([p for p in parts if len(p)], ignore_index=True)
    df.insert(0, "seed", seed)
    df.insert(0, "scenario", scenario)
    return df


def episode_figures(episodes: pd.DataFrame, ylabel: str = "tracking MSE") -> dict[str, Figure]:
    """Tracking MSE per episode for each scenario (median and IQR over seeds, per method),
    its axis labelled ``ylabel`` (the tracked state and its unit)."""
    from ilcirl_core.plotting import metric_curves

    figs = {}
    for sc, g in episodes.groupby("scenario", sort=False):
        long = g.melt(
            id_vars=["method", "seed", "episode"],
            value_vars=["mse_tracked"],
            var_name="metric",
            value_name="value",
        )
        figs[f"mse_{sc}"] = metric_curves(
            long,
            "mse_tracked",
            x="episode",
            group="method",
            title=f"{sc}: tracking MSE per episode (median, IQR over {g['seed'].nunique()} seeds)",
            ylabel=ylabel,
        )
    return figs


def summary_markdown(summary: pd.DataFrame) -> str:
    """The summary table as Markdown, one section per scenario."""
    lines = []
    for sc, g in summary.groupby("scenario", sort=False):
        lines += [
            f"### {sc}",
            "",
            "| method | metric | window | median | IQR | min | max | seeds |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in g.itertuples():
            lines.append(
                f"| {r.method} | {r.metric} | {r.window} | {r.median:.4g} | "
                f"{r.iqr:.3g} | {r.min:.4g} | {r.max:.4g} | {r.n_seeds} |"
            )
        lines.append("")
    return "\n".join(lines)
