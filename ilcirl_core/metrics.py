"""The one definition of every per-batch metric and every window statistic.

Per batch (the ILC study's batches, the environments' episodes, the evaluation episodes):
:func:`batch_metrics`. Over episodes of one run: :func:`window_stats` (the first episode,
the first 10, the last 100: Fig. 16's comparison). Over the batches of a converged study:
:func:`converged_means`. Over seeds: :func:`summarize_over_seeds` (median, IQR, min, max).

Metric names are plant-independent; the plant says which state is tracked and which is the
product (:class:`ilcirl_core.plant.BatchPlant`):

==========================  =======================================================
``mse_tracked``             mean over ``t = 1..N`` of ``(x_tr(t) − x_tr,nom(t))²``
``mse_state``               mean over ``t = 1..N`` and states of the deviation from the
                            nominal, each state divided by its observation half-range
``product_final``           the product state at ``T_f``
``product_error``           ``product_final`` minus the objective's setpoint
``econ_cost``               the economic objective (Eq. 57 = Eq. 56 on the batch)
``violations``              (step, row) pairs outside the path constraints, ``t = 1..N``
``input_violations``        (step, input) pairs outside the input bounds
``du_rms``                  RMS change of the inputs from the previous batch
``est_rmse_tracked``        RMS error of the filter's estimate of the tracked state
``est_err_final_<state>``   |estimate − truth| of each lab-measured state at ``T_f``
==========================  =======================================================
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from ilcirl_core.plant import BatchPlant, FloatArray

#: tolerance of the bound checks (numerical noise of a bound that is exactly active)
BOUND_TOL = 1e-9
#: windows of :func:`window_stats`: (name, n) with n > 0 the first n, n < 0 the last -n
WINDOWS: tuple[tuple[str, int], ...] = (("first_1", 1), ("first_10", 10), ("last_100", -100))


def batch_metrics(
    X: FloatArray,
    U: FloatArray,
    x_nom: FloatArray,
    plant: BatchPlant,
    *,
    U_prev: FloatArray | None = None,
    est: FloatArray | None = None,
) -> dict[str, float]:
    """Every per-batch metric of one batch (see the module docstring).

    Parameters
    ----------
    X
        True states ``x(0..N)``, shape ``(N + 1, n_x)``.
    U
        Applied inputs, shape ``(N, n_u)``.
    x_nom
        Nominal states ``x_nom(0..N)``, shape ``(N + 1, n_x)``.
    plant
        The controller's plant model (tracked and product states, bounds, objective).
    U_prev
        The previous batch's inputs, for ``du_rms``.
    est
        The filter's estimate of ``x(1..N)``, shape ``(N, n_x)``, for the ``est_*`` metrics.
    """
    X = np.asarray(X, float)
    U = np.asarray(U, float).reshape(len(U), plant.nu)
    x_nom = np.asarray(x_nom, float)
    i_tr, i_pr = plant.i_tracked, plant.i_product
    dev = (X[1:] - x_nom[1 : len(X)]) / plant.obs_half_range
    out = {
        "mse_tracked": float(np.mean((X[1:, i_tr] - x_nom[1 : len(X), i_tr]) ** 2)),
        "mse_state": float(np.mean(dev**2)),
        "product_final": float(X[-1, i_pr]),
        "econ_cost": plant.objective.value(X[-1], U),  # Eq. 57 (= Eq. 56 on the batch)
        "violations": float(plant.constraints.violations(X[1:], BOUND_TOL)),
        "input_violations": float(
            np.sum((plant.u_lb - BOUND_TOL > U) | (plant.u_ub + BOUND_TOL < U))
        ),
    }
    sp = plant.product_setpoint()
    if sp is not None:
        out["product_error"] = out["product_final"] - sp
    if U_prev is not None:
        out["du_rms"] = float(np.sqrt(np.mean((U - np.asarray(U_prev).reshape(U.shape)) ** 2)))
    if est is not None:
        est = np.asarray(est, float)
        out["est_rmse_tracked"] = float(np.sqrt(np.mean((est[:, i_tr] - X[1:, i_tr]) ** 2)))
        for j in plant.quality_outputs:
            out[f"est_err_final_{plant.state_names[j]}"] = float(abs(est[-1, j] - X[-1, j]))
    return out


def converged_window(batches: int) -> int:
    """How many final batches count as converged: half the study, at most 10, at least 1."""
    return max(1, min(10, batches // 2))


def converged_means(
    metrics: pd.DataFrame, names: Sequence[str] | None = None, by: str = "mode"
) -> pd.DataFrame:
    """Means over the :func:`converged_window` of a long per-batch metrics table.

    Parameters
    ----------
    metrics
        Long table ``(<by>, batch, metric, value)``.
    names
        Metrics to keep (all if None).
    by
        The column naming the compared controllers.

    Returns
    -------
    pandas.DataFrame
        ``(<by>, metric, value, window)``, ``window`` the number of batches averaged.
    """
    nb = int(metrics["batch"].max()) + 1
    tail = converged_window(nb)
    last = metrics[metrics["batch"] >= nb - tail]
    if names is not None:
        last = last[last["metric"].isin(list(names))]
    out = last.groupby([by, "metric"], sort=False)["value"].mean().reset_index()
    out["window"] = tail
    return out


#: metrics of the per-episode tables that the comparison windows summarize
COMPARISON_METRICS: tuple[str, ...] = (
    "mse_tracked",
    "mse_state",
    "product_final",
    "econ_cost",
    "violations",
    "return",
    "theta_mean",
    "imitation_mean",
    "fallbacks",
)


def window_stats(episodes: pd.DataFrame, by: Sequence[str], metrics: Sequence[str]) -> pd.DataFrame:
    """Per ``by`` group, metric and window: mean and spread over seeds.

    For each seed the metric is averaged over the window (:data:`WINDOWS`: the first
    episode, the first 10, the last 100); the table gives the mean, standard deviation
    (ddof 0), min and max of those per-seed values, the number of seeds and the episodes
    the window held (fewer than its name says in a short run, where the windows overlap).
    """
    rows: list[dict[str, Any]] = []
    by = list(by)
    for key, grp in episodes.groupby(by, sort=False):
        keyt = key if isinstance(key, tuple) else (key,)
        for metric in metrics:
            if metric not in grp:
                continue
            for wname, n in WINDOWS:
                vals, held = [], []
                for _, g in grp.groupby("seed", sort=True):
                    g = g.sort_values("episode")
                    w = g.head(n) if n > 0 else g.tail(-n)
                    vals.append(float(w[metric].mean()))
                    held.append(len(w))
                v = np.asarray(vals)
                rows.append(
                    {
                        **dict(zip(by, keyt, strict=True)),
                        "metric": metric,
                        "window": wname,
                        "mean": float(v.mean()),
                        "std": float(v.std()),
                        "min": float(v.min()),
                        "max": float(v.max()),
                        "n_seeds": len(v),
                        "episodes": min(held),
                    }
                )
    return pd.DataFrame(rows)


def episode_summary(
    raw: pd.DataFrame, keys: Sequence[str], metrics: Sequence[str], order: str
) -> pd.DataFrame:
    """Means of ``metrics`` over the episodes of each ``keys`` group, plus totals.

    Adds ``violations_sum`` and ``fallbacks_sum`` (totals over the episodes, where the
    columns exist), ``mse_tracked_last`` (the last episode by ``order``) and ``episodes``.
    """
    keys = list(keys)
    g = raw.groupby(keys, sort=False)
    out = g[[m for m in metrics if m in raw]].mean()
    for col in ("violations", "fallbacks"):
        if col in raw:
            out[f"{col}_sum"] = g[col].sum()
    out["mse_tracked_last"] = (
        raw.sort_values(order, kind="stable").groupby(keys, sort=False)["mse_tracked"].last()
    )
    out["episodes"] = g.size().astype("int64")
    return out.reset_index()


def summarize_over_seeds(rows: pd.DataFrame, by: Sequence[str]) -> pd.DataFrame:
    """Median, interquartile range, min and max over seeds of one value per seed.

    ``rows`` is long with the ``by`` columns, ``seed`` and ``value``.
    """
    g = rows.groupby(list(by), sort=False)["value"]
    out = g.agg(
        median="median",
        q25=lambda v: float(np.quantile(v, 0.25)),
        q75=lambda v: float(np.quantile(v, 0.75)),
        min="min",
        max="max",
        n_seeds="count",
    ).reset_index()
    out["iqr"] = out["q75"] - out["q25"]
    return out[[*by, "median", "iqr", "q25", "q75", "min", "max", "n_seeds"]]


def long_series(df: pd.DataFrame, step_col: str, prefix: str, cols: Sequence[str]) -> pd.DataFrame:
    """The long ``(step, metric, value)`` series of ``cols`` of ``df``, names ``prefix + col``."""
    parts = [
        pd.DataFrame(
            {
                "step": df[step_col].astype("int64"),
                "metric": f"{prefix}{c}",
                "value": df[c].astype("float64"),
            }
        )
        for c in cols
    ]
    return pd.concat(parts, ignore_index=True)
