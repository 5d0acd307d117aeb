"""Study stage ``exploration``: stage 5 for a grid of post-pretraining log-stds.

Not part of the main pipeline; ``flows/exploration.py`` runs it after ``rto``, ``ltv`` and
``pretrain`` (``ilcirl explore``; the study is described in ``docs/handover.md``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from ilcirl_core.config import ExperimentConfig
from ilcirl_core.stages import STAGE_READS, Progress, StageOutput, model_plant
from tasks._prefect import stage_task
from tasks._stage import StageSpec, Upstream
from tasks._work import online_steps

if TYPE_CHECKING:
    import pandas as pd
    from matplotlib.figure import Figure


def _compute(cfg: ExperimentConfig, upstream: Upstream, progress: Progress) -> StageOutput:
    from ilcirl_core.stages import run_exploration_study

    up, agent = upstream.tables, dict(upstream.blobs["pretrain"])
    log_stds = cfg.exploration.log_stds
    return run_exploration_study(
        cfg, up["rto"], up["ltv"], agent, log_stds, progress=progress, pretrain=up["pretrain"]
    )


def _figures(out: StageOutput, cfg: ExperimentConfig, upstream: Upstream) -> dict[str, Figure]:
    from ilcirl_core.figures import exploration_figure

    return {"exploration": exploration_figure(out.tables["study_seeds"], model_plant(cfg))}


def _report(tables: Mapping[str, pd.DataFrame]) -> list[tuple[str, pd.DataFrame]]:
    if "study" not in tables:
        return []
    return [("Training and agent-alone error per initial log-std", tables["study"])]


def _work(cfg: ExperimentConfig) -> float:
    """Stage 5's plant steps once per value of the grid."""
    return len(cfg.exploration.log_stds) * online_steps(cfg)


SPEC = StageSpec(
    name="exploration",
    version=3,
    reads=STAGE_READS["exploration"],
    upstream=("rto", "ltv", "pretrain"),
    compute=_compute,
    figures=_figures,
    report=_report,
    work=_work,
    description="stage 5 per post-pretraining log-std: training and agent-alone errors",
)


run = stage_task(SPEC)
