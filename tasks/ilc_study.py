"""Stage 3, ``ilc_study``: the hierarchical KF-ILC informer on the nonlinear plant (Sec. 4.2)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from ilcirl_core.config import ExperimentConfig
from ilcirl_core.stages import STAGE_READS, Progress, StageOutput, model_plant
from tasks._prefect import stage_task
from tasks._stage import StageSpec, Upstream

if TYPE_CHECKING:
    import pandas as pd
    from matplotlib.figure import Figure

_SUMMARY_COLUMNS = (
    "mode",
    "batch",
    "mse_tracked",
    "product_final",
    "econ_cost",
    "du_rms",
    "violations",
    "fallbacks",
    "est_rmse_tracked",
)


def _compute(cfg: ExperimentConfig, upstream: Upstream, progress: Progress) -> StageOutput:
    from ilcirl_core.stages import run_ilc_study

    up = upstream.tables
    return run_ilc_study(cfg, up["rto"], up["ltv"], progress=progress)


def _figures(out: StageOutput, cfg: ExperimentConfig, upstream: Upstream) -> dict[str, Figure]:
    from ilcirl_core.figures import ilc_study_figures

    nominal = upstream.tables["rto"]["trajectory"]
    return ilc_study_figures({**out.tables, "nominal": nominal}, model_plant(cfg))


def _report(tables: Mapping[str, pd.DataFrame]) -> list[tuple[str, pd.DataFrame]]:
    if "summary" not in tables:
        return []
    summary = tables["summary"]
    cols = [c for c in _SUMMARY_COLUMNS if c in summary]
    batches = ", ".join(str(b) for b in sorted(summary["batch"].unique()))
    return [(f"ILC convergence (batches {batches})", summary[cols])]


def _work(cfg: ExperimentConfig) -> float:
    """Plant steps with the informer deciding each one, over all compared controllers."""
    controllers = 4 if cfg.ilc.compare_modes else 1
    return float(cfg.ilc.batches * cfg.time.steps * controllers)


SPEC = StageSpec(
    name="ilc_study",
    version=2,
    reads=STAGE_READS["ilc_study"],
    upstream=("rto", "ltv"),
    compute=_compute,
    figures=_figures,
    report=_report,
    work=_work,
    description="KF-ILC convergence on the nonlinear plant vs each layer alone and open loop",
)


run = stage_task(SPEC)
