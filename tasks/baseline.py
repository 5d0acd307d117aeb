"""Stage 6, ``baseline``: plain PPO from scratch and the informer alone, same realizations."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from ilcirl_core.config import ExperimentConfig
from ilcirl_core.rl_stages import RL_STAGE_READS, run_baseline
from ilcirl_core.stages import Progress, StageOutput, Tables
from tasks._stage import StageSpec, stage_task

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def _compute(
    cfg: ExperimentConfig, upstream: Mapping[str, Tables], progress: Progress
) -> StageOutput:
    out = run_baseline(cfg, upstream["rto"], upstream["ltv"], progress=progress)
    out.tables["nominal"] = upstream["rto"]["trajectory"]
    return out


def _figures(out: StageOutput) -> dict[str, Figure]:
    from ilcirl_core.figures import baseline_figures

    return baseline_figures(out.tables)


SPEC = StageSpec(
    name="baseline",
    version=1,
    reads=RL_STAGE_READS["baseline"],
    upstream=("rto", "ltv"),
    compute=_compute,
    figures=_figures,
    description="plain PPO on the plant and the informer alone, same K, seeds and realizations",
)


run = stage_task(SPEC)
