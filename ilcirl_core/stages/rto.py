"""Stage 1, ``rto``: the economic optimum of Eq. 56, the nominal trajectory."""

from __future__ import annotations

import numpy as np
import pandas as pd

from ilcirl_core.config import ExperimentConfig
from ilcirl_core.plant import BatchPlant
from ilcirl_core.rto import RTOResult, solve_rto
from ilcirl_core.stages._common import StageOutput, Tables, make_simulator, model_plant
from ilcirl_core.stages.reads import STAGE_READS

#: top-level config fields the stage reads (and whose values key its artifact)
READS: tuple[str, ...] = STAGE_READS["rto"]


def run_rto(cfg: ExperimentConfig) -> StageOutput:
    """Stage 1: solve Eq. 56 on the model plant and tabulate the nominal trajectory."""
    plant = model_plant(cfg)
    res = solve_rto(plant, make_simulator(cfg, plant), tol=cfg.rto.tol, max_iter=cfg.rto.max_iter)
    metrics = {
        "objective": res.objective,
        "product_final": float(res.x[-1, plant.i_product]),
        "tracked_max": float(res.x[:, plant.i_tracked].max()),
        "tracked_min": float(res.x[:, plant.i_tracked].min()),
        **{f"mean_{name}": float(res.u[:, i].mean()) for i, name in enumerate(plant.input_names)},
        "iterations": float(res.iterations),
        "solve_time_s": res.solve_time_s,
    }
    summary = {"status": res.status, **metrics}
    return StageOutput(
        tables={"trajectory": rto_to_table(plant, res), "summary": pd.DataFrame([summary])},
        metrics=metrics,
        summary=summary,
    )


def rto_to_table(plant: BatchPlant, res: RTOResult) -> pd.DataFrame:
    """Wide nominal trajectory ``step, t, <states>, <inputs>`` (inputs NaN on the last row)."""
    N = res.u.shape[0]
    df = pd.DataFrame({"step": np.arange(N + 1, dtype=np.int32), "t": res.t})
    for j, name in enumerate(plant.state_names):
        df[name] = res.x[:, j]
    for i, name in enumerate(plant.input_names):
        df[name] = np.append(res.u[:, i], np.nan)
    return df


def nominal_from_tables(plant: BatchPlant, rto: Tables) -> tuple[np.ndarray, np.ndarray]:
    """``(x_nom (N+1, n_x), u_nom (N, n_u))`` from the RTO stage's ``trajectory`` table."""
    traj = rto["trajectory"].sort_values("step")
    x = traj[list(plant.state_names)].to_numpy(float)
    u = traj[list(plant.input_names)].to_numpy(float)[:-1]
    return x, u
