"""Stage 3, ``ilc_study``: the ILC convergence study (Section 4.2).

The informer controls the nonlinear plant (the repetitive disturbance offset, random
disturbances and measurement noise of ``disturbance``) for ``ilc.batches`` batches. The same
disturbance and noise realizations drive every compared controller: the hierarchical
informer, each layer alone and the nominal open-loop input.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pandas as pd

from ilcirl_core import metrics as M
from ilcirl_core.config import DisturbanceConfig, ExperimentConfig
from ilcirl_core.disturbances import DisturbanceProcess, Sensor
from ilcirl_core.ilc import HierarchicalILC
from ilcirl_core.ltv import LTVModel
from ilcirl_core.plant import BatchPlant, FloatArray
from ilcirl_core.simulate import Simulator
from ilcirl_core.stages._common import Progress, StageOutput, Tables
from ilcirl_core.stages.ltv import context
from ilcirl_core.stages.reads import STAGE_READS

#: top-level config fields the stage reads (and whose values key its artifact)
READS: tuple[str, ...] = STAGE_READS["ilc_study"]
#: controllers compared by the study, with the informer mode they use (None: open loop)
STUDY_MODES: dict[str, str | None] = {
    "hierarchical": "both",
    "b2b": "b2b",
    "within": "within",
    "open_loop": None,
}
#: metrics of the stage's scalar summary (means over the converged batches)
CONVERGED_METRICS: tuple[str, ...] = (
    "mse_tracked",
    "econ_cost",
    "product_final",
    "violations",
    "fallbacks",
    "est_rmse_tracked",
)
#: batches of the summary table (and the last)
SUMMARY_BATCHES: tuple[int, ...] = (0, 1, 2, 5, 10)


@dataclass(frozen=True)
class Realizations:
    """Disturbances and standard-normal measurement noise for ``K`` batches.

    Attributes
    ----------
    d
        Disturbance ``d_k(t)``, shape ``(K, N, n_d)`` (Eqs. 8-9).
    m
        Standard-normal online noise, shape ``(K, N, n_z)`` (step ``t`` measures ``x(t+1)``).
    n
        Standard-normal lab noise, shape ``(K, n_y)``.
    """

    d: FloatArray
    m: FloatArray
    n: FloatArray

    @property
    def batches(self) -> int:
        """Number of batches ``K``."""
        return int(self.d.shape[0])


def draw_realizations(
    cfg: DisturbanceConfig,
    plant: BatchPlant,
    steps: int,
    batches: int,
    rng: np.random.Generator,
) -> Realizations:
    """Draw every random quantity of ``batches`` batches from ``rng`` up front."""
    proc = DisturbanceProcess(cfg, steps, rng, nd=plant.nd)
    d = np.stack([proc.next_batch() for _ in range(batches)])
    m = rng.standard_normal((batches, steps, len(plant.online_outputs)))
    n = rng.standard_normal((batches, len(plant.quality_outputs)))
    return Realizations(d=d, m=m, n=n)


def run_batch(
    sim: Simulator,
    plant: BatchPlant,
    noise: DisturbanceConfig,
    d: FloatArray,
    m: FloatArray,
    n: FloatArray,
    controller: Callable[[int, FloatArray | None], FloatArray] | None = None,
    u_open_loop: FloatArray | None = None,
    on_end: Callable[[FloatArray, FloatArray], None] | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Run one batch of the nonlinear plant in closed loop.

    Parameters
    ----------
    sim
        Simulator of the true plant.
    plant
        Plant (for the measured outputs).
    noise
        Noise variances.
    d, m, n
        This batch's disturbance ``(N, n_d)``, standard-normal online ``(N, n_z)`` and lab
        ``(n_y,)`` noise.
    controller
        ``(t, z(t) or None) -> u(t)``; ignored when ``u_open_loop`` is given.
    u_open_loop
        Inputs applied open loop, ``(N, n_u)``.
    on_end
        Called with ``(z(N), y(T_f))`` at the end of the batch.

    Returns
    -------
    X, U
        States ``(N + 1, n_x)`` and applied inputs ``(N, n_u)``.
    """
    if controller is None and u_open_loop is None:
        raise ValueError("run_batch needs a controller or open-loop inputs")
    N = d.shape[0]
    online, lab = Sensor.online(plant, noise), Sensor.lab(plant, noise)  # Eq. 1
    X = np.zeros((N + 1, plant.nx))
    U = np.zeros((N, plant.nu))
    X[0] = plant.x0
    z: FloatArray | None = None
    for t in range(N):
        if u_open_loop is not None:
            u = np.asarray(u_open_loop[t], float)
        else:
            assert controller is not None
            u = np.asarray(controller(t, z), float)
        U[t] = np.clip(u, plant.u_lb, plant.u_ub)
        X[t + 1] = sim.step(X[t], U[t], d[t])
        z = online.reading(X[t + 1], m[t])
    if on_end is not None and z is not None:
        on_end(z, lab.reading(X[N], n))
    return X, U


def run_study_mode(
    mode: str,
    model: LTVModel,
    plant: BatchPlant,
    sim: Simulator,
    cfg: ExperimentConfig,
    real: Realizations,
    progress: Callable[[], None] | None = None,
) -> tuple[list[FloatArray], list[FloatArray], list[FloatArray | None], list[dict[str, float]]]:
    """Run one compared controller over all batches of ``real``.

    Returns per batch: states, inputs, the filter's end-of-batch estimate (None open loop)
    and the metrics (:func:`ilcirl_core.metrics.batch_metrics` plus ``fallbacks``).
    """
    inf_mode = STUDY_MODES[mode]
    informer = None
    if inf_mode is not None:
        informer = HierarchicalILC(
            model, plant, cfg.ilc.model_copy(update={"mode": inf_mode}), cfg.disturbance
        )
    Xs, Us, Es, Ms = [], [], [], []
    U_prev = None
    for k in range(real.batches):
        if informer is not None and k > 0:
            informer.start_batch()
        X, U = run_batch(
            sim,
            plant,
            cfg.disturbance,
            real.d[k],
            real.m[k],
            real.n[k],
            controller=None if informer is None else informer.action,
            u_open_loop=model.u_nom if informer is None else None,
            on_end=None if informer is None else informer.end_batch,
        )
        est = None if informer is None else informer.estimated_trajectory()
        met = M.batch_metrics(X, U, model.x_nom, plant, U_prev=U_prev, est=est)
        met["fallbacks"] = float(informer.fallback_history[-1]) if informer else 0.0
        Xs.append(X)
        Us.append(U)
        Es.append(est)
        Ms.append(met)
        U_prev = U
        if progress is not None:
            progress()
    return Xs, Us, Es, Ms


def _batch_table(
    plant: BatchPlant, mode: str, k: int, X: FloatArray, U: FloatArray, d: FloatArray,
    E: FloatArray | None, t_grid: FloatArray,
) -> pd.DataFrame:  # fmt: skip
    """Wide per-step table of one batch: states, inputs, disturbances and estimates."""
    N = len(U)
    df = pd.DataFrame(
        {"mode": mode, "batch": np.int32(k), "step": np.arange(N + 1, dtype=np.int32), "t": t_grid}
    )
    for j, name in enumerate(plant.state_names):
        df[name] = X[:, j]
    for i, name in enumerate(plant.input_names):
        df[name] = np.append(U[:, i], np.nan)
    for i, name in enumerate(plant.disturbance_names):
        df[name] = np.append(d[:, i], np.nan)
    for j, name in enumerate(plant.state_names):
        df[f"est_{name}"] = np.nan if E is None else np.append(X[0, j], E[:, j])
    return df


def run_study(
    cfg: ExperimentConfig,
    model: LTVModel,
    plant: BatchPlant,
    sim: Simulator,
    progress: Progress | None = None,
) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """The convergence study of Section 4.2 on given models.

    Parameters
    ----------
    cfg
        Experiment config (``ilc``, ``disturbance``, ``seed``).
    model
        Lifted LTV model.
    plant
        The controller's plant model.
    sim
        Simulator of the true plant.
    progress
        Optional ``(done, total)`` callback, one call per simulated batch.

    Returns
    -------
    trajectories, metrics, summary
        Wide per-step trajectories (``mode, batch, step, t, states, inputs, disturbances,
        est_*``), long per-batch metrics (``mode, batch, metric, value``) and the summary
        table at batches 0, 1, 2, 5, 10 and the last.
    """
    K, N = cfg.ilc.batches, cfg.time.steps
    real = draw_realizations(cfg.disturbance, plant, N, K, np.random.default_rng([cfg.seed, 3]))
    if cfg.ilc.compare_modes:
        modes = list(STUDY_MODES)
    else:
        modes = [next(m for m, v in STUDY_MODES.items() if v == cfg.ilc.mode), "open_loop"]
    total, done = K * len(modes), 0

    def tick() -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, total)

    traj_parts, met_rows = [], []
    t_grid = np.linspace(0.0, cfg.time.horizon, N + 1)
    for mode in modes:
        Xs, Us, Es, Ms = run_study_mode(mode, model, plant, sim, cfg, real, tick)
        for k, (X, U, E, met) in enumerate(zip(Xs, Us, Es, Ms, strict=True)):
            traj_parts.append(_batch_table(plant, mode, k, X, U, real.d[k], E, t_grid))
            met_rows += [
                {"mode": mode, "batch": k, "metric": key, "value": val} for key, val in met.items()
            ]
    traj = pd.concat(traj_parts, ignore_index=True)
    long = pd.DataFrame(met_rows).astype({"batch": "int32", "value": "float64"})
    return traj, long, summarize_study(long, K)


def summarize_study(metrics: pd.DataFrame, batches: int) -> pd.DataFrame:
    """Wide table of the metrics at batches 0, 1, 2, 5, 10 and the last, per mode."""
    picks = sorted({b for b in SUMMARY_BATCHES if b < batches} | {batches - 1})
    sub = metrics[metrics["batch"].isin(picks)]
    wide = sub.pivot_table(index=["mode", "batch"], columns="metric", values="value")
    order = {m: i for i, m in enumerate(STUDY_MODES)}
    wide = wide.reset_index()
    wide["_o"] = wide["mode"].map(order)
    return wide.sort_values(["_o", "batch"]).drop(columns="_o").reset_index(drop=True)


def run_ilc_study(
    cfg: ExperimentConfig, rto: Tables, ltv: Tables, progress: Progress | None = None
) -> StageOutput:
    """Stage 3: the hierarchical KF-ILC on the nonlinear plant vs its layers and open loop."""
    plant, model, sim = context(cfg, rto, ltv)
    traj, met, summary = run_study(cfg, model, plant, sim, progress=progress)
    series = pd.DataFrame(
        {
            "step": met["batch"].astype("int64"),
            "metric": met["mode"] + "/" + met["metric"],
            "value": met["value"].astype(float),
        }
    )
    conv = M.converged_means(met, CONVERGED_METRICS)
    metrics = {
        f"{r['mode']}/{r['metric']}_last{r['window']}": float(r["value"])
        for r in conv.to_dict("records")
    }
    return StageOutput(
        tables={"trajectories": traj, "metrics": met, "summary": summary},
        metrics=metrics,
        series=series,
        summary={
            "batches": cfg.ilc.batches,
            "modes": sorted(met["mode"].unique().tolist()),
            **metrics,
        },
    )
