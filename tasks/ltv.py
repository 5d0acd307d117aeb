"""Stage 2, ``ltv``: linearization and lifting along the nominal trajectory (Eqs. 1-6)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from prefect import task

from ilcirl_core.config import ExperimentConfig
from ilcirl_core.stages import STAGE_READS, Progress, StageOutput, Tables, run_ltv
from tasks._stage import StageSpec, stage_state, task_options
from tasks.store import Manifest

if TYPE_CHECKING:
    from matplotlib.figure import Figure
    from prefect.states import State


def _compute(
    cfg: ExperimentConfig, upstream: Mapping[str, Tables], progress: Progress
) -> StageOutput:
    return run_ltv(cfg, upstream["rto"])


def _figures(out: StageOutput) -> dict[str, Figure]:
    from matplotlib.figure import Figure

    val = out.tables["validation"]
    fig = Figure(figsize=(6, 3.5))
    ax = fig.subplots()
    ax.bar(val["state"], val["rel_error"])
    ax.set_ylabel("relative error")
    ax.set_title("LTV prediction error on perturbed batches")
    return {"validation": fig}


SPEC = StageSpec(
    name="ltv",
    version=1,
    reads=STAGE_READS["ltv"],
    upstream=("rto",),
    compute=_compute,
    figures=_figures,
    description="LTV model A(t), B_u(t), B_d(t), lifted matrices, validation errors",
)


@task(**task_options(SPEC))
def run(
    cfg: ExperimentConfig,
    upstream: Mapping[str, Manifest] | None = None,
    refresh: bool = False,
    parent_run_id: str | None = None,
) -> State:
    """Prefect task of stage 2; the result is the artifact's manifest (see ``tasks._stage``)."""
    return stage_state(SPEC, cfg, upstream, refresh=refresh, parent_run_id=parent_run_id)
