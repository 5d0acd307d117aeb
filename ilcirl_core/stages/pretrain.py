"""Stage 4, ``pretrain``: Algorithm 1 (PPO imitating the informer) and behaviour cloning.

Both start from the same seeded initialization and never touch the nonlinear plant: the
informer drives the lifted LTV model (:class:`ilcirl_core.rl.envs.PretrainEnv`). Each
agent's deterministic imitation error is measured on held-out batches.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from ilcirl_core.config import ExperimentConfig
from ilcirl_core.ltv import LTVModel
from ilcirl_core.metrics import long_series
from ilcirl_core.plant import BatchPlant
from ilcirl_core.rl import envs
from ilcirl_core.rl.agent_io import save_agent
from ilcirl_core.rl.bc import behaviour_clone, collect_informer_pairs
from ilcirl_core.rl.evaluation import evaluate_imitation
from ilcirl_core.rl.ppo import make_ppo
from ilcirl_core.rl.threads import single_thread
from ilcirl_core.rl.training import train_episodes, trajectory_table
from ilcirl_core.stages._common import Progress, StageOutput, Tables
from ilcirl_core.stages.ltv import context
from ilcirl_core.stages.reads import STAGE_READS

#: top-level config fields the stage reads (and whose values key its artifact)
READS: tuple[str, ...] = STAGE_READS["pretrain"]


@dataclass(frozen=True)
class _Pretrained:
    """One pretraining method's agent, wall time, sample count and held-out error."""

    blob: bytes
    wall_s: float
    samples: int
    evaluation: dict[str, float]


def _run_algorithm1(
    cfg: ExperimentConfig,
    plant: BatchPlant,
    model: LTVModel,
    progress: Progress | None,
    total: int,
) -> tuple[_Pretrained, dict[str, float], pd.DataFrame, pd.DataFrame]:
    """Algorithm 1: PPO on the informer-driven LTV env, ``pretrain.episodes`` episodes.

    Returns the result, the held-out error of the initial policy, the per-episode curve and
    the per-step trajectories.
    """
    pc, seed = cfg.pretrain, cfg.seed
    ppo = make_ppo(cfg, envs.PretrainEnv(cfg, model, plant, seed=seed, teacher=True), seed)
    init_eval = evaluate_imitation(cfg, plant, model, ppo, pc.eval_episodes)
    t0 = time.perf_counter()
    cb = train_episodes(ppo, pc.episodes, model.N, progress, 0, total)
    wall = time.perf_counter() - t0
    curve = pd.DataFrame(cb.rows)
    curve.insert(0, "episode_index", np.arange(1, len(curve) + 1))
    res = _Pretrained(
        save_agent(ppo),
        wall,
        pc.episodes * model.N,
        evaluate_imitation(cfg, plant, model, ppo, pc.eval_episodes),
    )
    return res, init_eval, curve, trajectory_table(cb.trajectories, "ppo_pretrain", seed, cfg.dt)


def _run_bc(
    cfg: ExperimentConfig,
    plant: BatchPlant,
    model: LTVModel,
    progress: Progress | None,
    total: int,
) -> tuple[_Pretrained, pd.DataFrame, pd.DataFrame]:
    """Behaviour cloning of the same seeded initial policy on ``pretrain.bc_batches``
    informer batches; returns the result, the per-epoch curve and the pairs."""
    pc, seed = cfg.pretrain, cfg.seed
    t0 = time.perf_counter()
    X, U = collect_informer_pairs(cfg, plant, model, pc.bc_batches, seed)
    collect_s = time.perf_counter() - t0
    if progress is not None:
        progress(pc.episodes + pc.bc_batches, total)
    bc = make_ppo(cfg, envs.PretrainEnv(cfg, model, plant, seed=seed), seed)
    res = behaviour_clone(
        bc, X, U, pc, batch_size=cfg.ppo.batch_size, seed=seed, u_lb=plant.u_lb, u_ub=plant.u_ub
    )
    if progress is not None:
        progress(pc.episodes + pc.bc_batches + pc.bc_epochs, total)
    curve = pd.DataFrame(
        {
            "epoch": np.arange(1, len(res.loss) + 1),
            "loss_raw": res.loss,
            # RMS input error in the plant's input scale (raw units are 2/(u_ub - u_lb))
            "rmse_input": np.sqrt(res.loss) * float(np.mean(0.5 * (plant.u_ub - plant.u_lb))),
            "wall_s": collect_s + np.asarray(res.elapsed_s),
        }
    )
    out = _Pretrained(
        save_agent(bc),
        collect_s + res.elapsed_s[-1],
        res.samples,
        evaluate_imitation(cfg, plant, model, bc, pc.eval_episodes),
    )
    return out, curve, pairs_table(X, U, plant)


def pairs_table(obs: np.ndarray, u_ilc: np.ndarray, plant: BatchPlant) -> pd.DataFrame:
    """The behaviour-cloning pairs as a table: ``obs_0..obs_{d-1}`` and ``u_ilc_<input>``."""
    df = pd.DataFrame(
        np.asarray(obs, np.float32), columns=[f"obs_{i}" for i in range(obs.shape[1])]
    )
    for i, name in enumerate(plant.input_names):
        df[f"u_ilc_{name}"] = np.asarray(u_ilc, float)[:, i]
    return df


def pairs_from_table(table: pd.DataFrame, plant: BatchPlant) -> tuple[np.ndarray, np.ndarray]:
    """``(observations (n, d) float32, u_ILC (n, n_u))`` of :func:`pairs_table`."""
    obs_cols = [c for c in table.columns if c.startswith("obs_")]
    u_cols = [f"u_ilc_{name}" for name in plant.input_names]
    return table[obs_cols].to_numpy(np.float32), table[u_cols].to_numpy(float)


@single_thread
def run_pretrain(
    cfg: ExperimentConfig, rto: Tables, ltv: Tables, progress: Progress | None = None
) -> StageOutput:
    """Stage 4: Algorithm 1 (PPO imitation) and behaviour cloning, compared.

    ``pretrain.method`` picks the agent stored as ``agent.zip``; both are also stored
    (``agent_ppo.zip``, ``agent_bc.zip``). The log-std is left as trained (PPO) or at its
    initial value (BC); stage 5 sets it to ``online.log_std_init``.

    Returns
    -------
    StageOutput
        Tables ``ppo_curve`` (per episode: stochastic imitation error, return, wall time),
        ``bc_curve`` (per epoch: MSE of the raw mean, RMS input error, wall time),
        ``comparison`` (per method: wall time, held-out imitation error),
        ``trajectories`` (Algorithm 1's episodes) and ``bc_pairs`` (the observations and
        the informer's inputs behaviour cloning fitted, replayed by stage 5).
    """
    pc = cfg.pretrain
    plant, model, _ = context(cfg, rto, ltv)
    total = pc.episodes + pc.bc_batches + pc.bc_epochs + 1
    ppo, init_eval, ppo_curve, ptraj = _run_algorithm1(cfg, plant, model, progress, total)
    bc, bc_curve, pairs = _run_bc(cfg, plant, model, progress, total)
    if progress is not None:
        progress(total, total)
    runs = {"ppo": ppo, "bc": bc}
    rows: list[dict[str, Any]] = [{"method": "init", "wall_s": 0.0, "samples": 0, **init_eval}]
    rows += [
        {"method": m, "wall_s": r.wall_s, "samples": r.samples, **r.evaluation}
        for m, r in runs.items()
    ]
    blobs = {f"agent_{m}.zip": r.blob for m, r in runs.items()}
    blobs["agent.zip"] = blobs[f"agent_{pc.method}.zip"]
    series = pd.concat(
        [
            long_series(ppo_curve, "episode_index", "ppo/", ["imitation_mean", "return", "wall_s"]),
            long_series(bc_curve, "epoch", "bc/", ["loss_raw", "rmse_input", "wall_s"]),
        ],
        ignore_index=True,
    )
    metrics = {f"{m}_imitation_mae": r.evaluation["imitation_mae"] for m, r in runs.items()}
    metrics |= {"init_imitation_mae": init_eval["imitation_mae"]}
    metrics |= {f"{m}_wall_s": r.wall_s for m, r in runs.items()}
    return StageOutput(
        tables={
            "ppo_curve": ppo_curve,
            "bc_curve": bc_curve,
            "comparison": pd.DataFrame(rows),
            "trajectories": ptraj,
            "bc_pairs": pairs,
        },
        metrics=metrics,
        series=series,
        blobs=blobs,
        summary={"method": pc.method, **metrics},
    )
