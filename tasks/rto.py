"""Stage 1, ``rto``: the economic optimum of Eq. 56, the nominal trajectory."""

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


def _compute(cfg: ExperimentConfig, upstream: Upstream, progress: Progress) -> StageOutput:
    from ilcirl_core.stages import run_rto

    return run_rto(cfg)


def _figures(out: StageOutput, cfg: ExperimentConfig, upstream: Upstream) -> dict[str, Figure]:
    from ilcirl_core.figures import nominal_figure

    return {"trajectory": nominal_figure(out.tables["trajectory"], model_plant(cfg))}


def _report(tables: Mapping[str, pd.DataFrame]) -> list[tuple[str, pd.DataFrame]]:
    return [("RTO result (Eq. 56)", tables["summary"])] if "summary" in tables else []


def _work(cfg: ExperimentConfig) -> float:
    """RK4 sub-steps of one pass over the batch (IPOPT iterates over the whole grid)."""
    return float(cfg.time.steps * cfg.time.rk4_substeps)


SPEC = StageSpec(
    name="rto",
    version=2,
    reads=STAGE_READS["rto"],
    compute=_compute,
    figures=_figures,
    report=_report,
    work=_work,
    description="economic optimal control (Eq. 56): nominal trajectory, solver status",
)


run = stage_task(SPEC)
