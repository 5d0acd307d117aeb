"""Stage 4, ``pretrain``: Algorithm 1 (PPO imitation of the informer) and behaviour cloning."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from ilcirl_core.config import ExperimentConfig
from ilcirl_core.stages import STAGE_READS, Progress, StageOutput, model_plant
from tasks._prefect import stage_task
from tasks._stage import StageSpec, Upstream
from tasks._work import pretrain_steps

if TYPE_CHECKING:
    import pandas as pd
    from matplotlib.figure import Figure


def _compute(cfg: ExperimentConfig, upstream: Upstream, progress: Progress) -> StageOutput:
    from ilcirl_core.stages import run_pretrain

    up = upstream.tables
    return run_pretrain(cfg, up["rto"], up["ltv"], progress=progress)


def _figures(out: StageOutput, cfg: ExperimentConfig, upstream: Upstream) -> dict[str, Figure]:
    from ilcirl_core.figures import pretrain_figures

    nominal = upstream.tables["rto"]["trajectory"]
    return pretrain_figures({**out.tables, "nominal": nominal}, model_plant(cfg))


def _report(tables: Mapping[str, pd.DataFrame]) -> list[tuple[str, pd.DataFrame]]:
    if "comparison" not in tables:
        return []
    return [("Pretraining: imitation error against wall time", tables["comparison"])]


SPEC = StageSpec(
    name="pretrain",
    version=3,
    reads=STAGE_READS["pretrain"],
    upstream=("rto", "ltv"),
    compute=_compute,
    figures=_figures,
    report=_report,
    work=pretrain_steps,
    description="offline pretraining on the LTV model: Algorithm 1 and behaviour cloning",
)


run = stage_task(SPEC)
