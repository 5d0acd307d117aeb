"""Stage 7, ``compare``: IL-CIRL against plain PPO and the informer alone (Fig. 16)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from ilcirl_core.config import ExperimentConfig
from ilcirl_core.stages import Progress, StageOutput, model_plant
from tasks._prefect import stage_task
from tasks._stage import StageSpec, Upstream

if TYPE_CHECKING:
    import pandas as pd
    from matplotlib.figure import Figure

_HEADLINE_METRICS = (
    "mse_tracked",
    "mse_state",
    "product_final",
    "econ_cost",
    "violations",
    "theta_mean",
)
_EVALUATION_COLUMNS = (
    "method",
    "seed",
    "mode",
    "mse_tracked",
    "product_final",
    "econ_cost",
    "violations",
    "fallbacks",
)


def _compute(cfg: ExperimentConfig, upstream: Upstream, progress: Progress) -> StageOutput:
    from ilcirl_core.stages import run_compare

    return run_compare(upstream.tables["online"], upstream.tables["baseline"])


def _figures(out: StageOutput, cfg: ExperimentConfig, upstream: Upstream) -> dict[str, Figure]:
    from ilcirl_core.figures import comparison_figures

    episodes, evaluation = out.tables["episodes"], out.tables.get("evaluation")
    return comparison_figures(episodes, evaluation, model_plant(cfg))


def _work(cfg: ExperimentConfig) -> float:
    """Episodes summarized (three methods per seed)."""
    return float(3 * len(cfg.online.seeds) * cfg.online.episodes)


def _report(tables: Mapping[str, pd.DataFrame]) -> list[tuple[str, pd.DataFrame]]:
    if "comparison" not in tables:
        return []
    comp = tables["comparison"]
    comp = comp[comp["metric"].isin(_HEADLINE_METRICS)]
    held = ["episodes"] if "episodes" in comp else []  # the episodes each window held
    wide = comp.pivot_table(index=["metric", "window", *held], columns="method", values="mean")
    out = [("IL-CIRL vs plain PPO vs informer alone (mean over seeds)", wide.reset_index())]
    ev = tables.get("evaluation")
    if ev is not None and len(ev):
        last = ev[ev["train_episode"] == ev["train_episode"].max()]
        cols = [c for c in _EVALUATION_COLUMNS if c in last]
        out.append(("Deterministic evaluation at the end of training", last[cols]))
    return out


SPEC = StageSpec(
    name="compare",
    version=3,
    reads=(),
    upstream=("online", "baseline"),
    compute=_compute,
    figures=_figures,
    report=_report,
    work=_work,
    description="comparison table IL-CIRL vs PPO vs informer alone (first, first 10, last 100)",
    mlflow_tables=("comparison",),
)


run = stage_task(SPEC)
