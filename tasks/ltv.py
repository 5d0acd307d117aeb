"""Stage 2, ``ltv``: linearization and lifting along the nominal trajectory (Eqs. 1-6)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from ilcirl_core.config import ExperimentConfig
from ilcirl_core.stages import STAGE_READS, Progress, StageOutput
from tasks._prefect import stage_task
from tasks._stage import StageSpec, Upstream

if TYPE_CHECKING:
    import pandas as pd
    from matplotlib.figure import Figure


def _compute(cfg: ExperimentConfig, upstream: Upstream, progress: Progress) -> StageOutput:
    from ilcirl_core.stages import run_ltv

    return run_ltv(cfg, upstream.tables["rto"])


def _figures(out: StageOutput, cfg: ExperimentConfig, upstream: Upstream) -> dict[str, Figure]:
    from matplotlib.figure import Figure

    val = out.tables["validation"]
    fig = Figure(figsize=(6, 3.5))
    ax = fig.subplots()
    ax.bar(val["state"], val["rel_error"])
    ax.set_ylabel("relative error")
    ax.set_title("LTV prediction error on perturbed batches")
    return {"validation": fig}


def _report(tables: Mapping[str, pd.DataFrame]) -> list[tuple[str, pd.DataFrame]]:
    if "validation" not in tables:
        return []
    return [("LTV prediction error on perturbed batches", tables["validation"])]


def _work(cfg: ExperimentConfig) -> float:
    """Simulated plant steps: the nominal batch and the perturbed validation batches."""
    return float((cfg.ltv.validation_batches + 1) * cfg.time.steps)


SPEC = StageSpec(
    name="ltv",
    version=1,
    reads=STAGE_READS["ltv"],
    upstream=("rto",),
    compute=_compute,
    figures=_figures,
    report=_report,
    work=_work,
    description="LTV model A(t), B_u(t), B_d(t), lifted matrices, validation errors",
)


run = stage_task(SPEC)
