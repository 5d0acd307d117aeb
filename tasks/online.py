"""Stage 5, ``online``: Algorithm 2, online fusion training on the nonlinear plant."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from ilcirl_core.config import ExperimentConfig
from ilcirl_core.stages import STAGE_READS, Progress, StageOutput, model_plant
from tasks._prefect import stage_task
from tasks._stage import StageSpec, Upstream
from tasks._work import online_steps, seed_workers
from tasks.store import Manifest

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from tasks.tracking import Tracker


def _compute(cfg: ExperimentConfig, upstream: Upstream, progress: Progress) -> StageOutput:
    from ilcirl_core.stages import run_online

    up, agent = upstream.tables, dict(upstream.blobs["pretrain"])
    return run_online(
        cfg,
        up["rto"],
        up["ltv"],
        agent,
        progress=progress,
        pretrain=up["pretrain"],
        workers=seed_workers(cfg),
    )


def _figures(out: StageOutput, cfg: ExperimentConfig, upstream: Upstream) -> dict[str, Figure]:
    from ilcirl_core.figures import online_figures

    nominal = upstream.tables["rto"]["trajectory"]
    return online_figures({**out.tables, "nominal": nominal}, model_plant(cfg))


def _track(
    tracker: Tracker,
    run_id: str,
    manifest: Manifest,
    cfg: ExperimentConfig,
    upstream: Mapping[str, Manifest],
) -> None:
    """The stored agent's lean controller, logged and registered as an MLflow model."""
    from tasks.controller_model import log_controller

    log_controller(tracker, run_id, manifest, cfg, upstream)


SPEC = StageSpec(
    name="online",
    version=4,
    reads=STAGE_READS["online"],
    upstream=("rto", "ltv", "pretrain"),
    compute=_compute,
    figures=_figures,
    work=online_steps,
    description="online IL-CIRL: pretrained agent fused with the informer, K episodes (Eqs. 43-44)",
    track=_track,
)


run = stage_task(SPEC)
