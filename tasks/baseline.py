"""Stage 6, ``baseline``: plain PPO from scratch and the informer alone, same realizations."""

from __future__ import annotations

from typing import TYPE_CHECKING

from ilcirl_core.config import ExperimentConfig
from ilcirl_core.stages import STAGE_READS, Progress, StageOutput, model_plant
from tasks._prefect import stage_task
from tasks._stage import StageSpec, Upstream
from tasks._work import baseline_steps, seed_workers

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def _compute(cfg: ExperimentConfig, upstream: Upstream, progress: Progress) -> StageOutput:
    from ilcirl_core.stages import run_baseline

    up = upstream.tables
    return run_baseline(cfg, up["rto"], up["ltv"], progress=progress, workers=seed_workers(cfg))


def _figures(out: StageOutput, cfg: ExperimentConfig, upstream: Upstream) -> dict[str, Figure]:
    from ilcirl_core.figures import baseline_figures

    nominal = upstream.tables["rto"]["trajectory"]
    return baseline_figures({**out.tables, "nominal": nominal}, model_plant(cfg))


SPEC = StageSpec(
    name="baseline",
    version=4,
    reads=STAGE_READS["baseline"],
    upstream=("rto", "ltv"),
    compute=_compute,
    figures=_figures,
    work=baseline_steps,
    description="plain PPO on the plant and the informer alone, same K, seeds and realizations",
)


run = stage_task(SPEC)
