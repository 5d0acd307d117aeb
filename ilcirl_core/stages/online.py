"""Stages 5 and 6: online IL-CIRL (Algorithm 2) and the plain-PPO baseline (Section 4.5).

Seeds. Both run once per seed ``s`` in ``online.seeds``; PPO is seeded with ``s`` and the
environments' first reset is ``reset(seed=s)``, so the IL-CIRL agent, plain PPO and the
informer alone see the same disturbance and noise realizations episode by episode. The
per-seed loop is :func:`ilcirl_core.rl.training.train_seed` for both.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from functools import partial

import numpy as np
import pandas as pd

from ilcirl_core.config import ExperimentConfig
from ilcirl_core.ltv import LTVModel
from ilcirl_core.metrics import COMPARISON_METRICS, long_series, window_stats
from ilcirl_core.parallel import run_in_order
from ilcirl_core.plant import BatchPlant
from ilcirl_core.rl import envs
from ilcirl_core.rl.agent_io import load_agent
from ilcirl_core.rl.evaluation import evaluation_outputs
from ilcirl_core.rl.ppo import make_ppo, set_log_std
from ilcirl_core.rl.spaces import raw_from_input
from ilcirl_core.rl.threads import single_thread
from ilcirl_core.rl.training import SeedRun, episodes_table, train_seed
from ilcirl_core.simulate import Simulator
from ilcirl_core.stages._common import Progress, StageOutput, Tables, model_plant
from ilcirl_core.stages.ltv import context
from ilcirl_core.stages.pretrain import pairs_from_table
from ilcirl_core.stages.reads import STAGE_READS

#: top-level config fields the stages read (and whose values key their artifacts)
READS: tuple[str, ...] = STAGE_READS["online"]


@single_thread
def run_online(
    cfg: ExperimentConfig,
    rto: Tables,
    ltv: Tables,
    pretrain_blobs: dict[str, bytes],
    progress: Progress | None = None,
    workers: int = 1,
    pretrain: Tables | None = None,
) -> StageOutput:
    """Stage 5: Algorithm 2, the pretrained agent on ``OnlineFusionEnv`` for K episodes.

    Per seed in ``online.seeds``: a Table-2 PPO seeded with ``s`` gets the pretrained
    policy weights (``pretrain_blobs["agent.zip"]``), its log-std set to
    ``online.log_std_init``, and trains for exactly ``K = online.episodes`` episodes (fresh
    optimizer state). θ follows Eq. 44 with the episode index.

    Evaluation: before the first training episode, after every ``online.eval_every``
    episodes and after the last, ``online.eval_episodes`` deterministic batches per mode
    (agent alone θ = 0, fused with Eq. 44 at the current ``k``, informer alone θ = 1) on the
    held-out stream of the seed. It never updates the agent nor touches the training env,
    so the training run is bit-identical with or without it.

    ``workers > 1`` trains the seeds in that many processes (the same results; progress is
    then reported per finished seed).

    The hand-over options (``online.replay_weight`` with the pretrain stage's ``bc_pairs``
    table, ``online.log_std_final``, ``online.actor_lr_final``, ``online.imitation_weight``)
    and the teacher's tracking term (``ilc.teacher_tracking_weight``) shape the training;
    the evaluation always uses the paper's informer.

    Returns
    -------
    StageOutput
        See :func:`episode_output`; blobs ``agent_seed<s>.zip`` and ``agent.zip`` (first
        seed).
    """
    seeds, K = cfg.online.seeds, cfg.online.episodes
    serial = workers <= 1 or len(seeds) == 1
    replay = None
    if cfg.online.replay_weight > 0:
        if pretrain is None or "bc_pairs" not in pretrain:
            raise ValueError("online.replay_weight > 0 needs the pretrain stage's bc_pairs table")
        replay = pairs_from_table(pretrain["bc_pairs"], model_plant(cfg))
    fn = partial(
        _online_seed,
        cfg,
        dict(rto),  # plain dicts: a read-only mapping view cannot be sent to a worker process
        dict(ltv),
        pretrain_blobs["agent.zip"],
        replay,
        progress if serial else None,
    )
    runs = run_in_order(
        fn, list(enumerate(seeds)), workers, _seed_progress(progress, serial, K, len(seeds))
    )
    return episode_output(runs, seeds=seeds)


def _seed_progress(
    progress: Progress | None, serial: bool, per_seed: int, n: int
) -> Callable[[int], None] | None:
    """Progress per finished seed when the seeds run in other processes."""
    if progress is None or serial:
        return None
    return lambda done: progress(done * per_seed, n * per_seed)


@single_thread
def _online_seed(
    cfg: ExperimentConfig,
    rto: Tables,
    ltv: Tables,
    pretrained: bytes,
    replay: tuple[np.ndarray, np.ndarray] | None,
    progress: Progress | None,
    item: tuple[int, int],
) -> SeedRun:
    """One seed of stage 5 (``item = (index, seed)``)."""
    i, s = item
    o = cfg.online
    ctx = context(cfg, rto, ltv)
    plant, model, sim = ctx
    env = envs.OnlineFusionEnv(cfg, model, plant, sim, seed=s, K=o.episodes, teacher=True)
    agent = make_ppo(
        cfg,
        env,
        s,
        log_std_init=o.log_std_init,
        imitation_weight=o.imitation_weight,
        imitation_schedule=o.imitation_schedule,
    )
    agent.policy.load_state_dict(load_agent(pretrained).policy.state_dict())
    set_log_std(agent, o.log_std_init)
    raw = None if replay is None else raw_from_input(replay[1], plant.u_lb, plant.u_ub)
    agent.hand_over(
        replay=None if replay is None or raw is None else (replay[0], raw, o.replay_weight),
        log_std=None if o.log_std_final is None else (o.log_std_init, o.log_std_final),
        actor_lr_final=o.actor_lr_final,
        seed=s,
    )
    return train_seed(
        cfg,
        ctx,
        agent,
        method="ilcirl",
        seed=s,
        K=o.episodes,
        progress=progress,
        offset=i * o.episodes,
        grand_total=o.episodes * len(o.seeds),
    )


def run_informer_alone(
    cfg: ExperimentConfig,
    plant: BatchPlant,
    model: LTVModel,
    sim: Simulator,
    seed: int,
    episodes: int,
) -> pd.DataFrame:
    """The informer alone (θ = 1) on the stage-5/6 realizations of ``seed``."""
    env = envs.OnlineFusionEnv(cfg, model, plant, sim, seed=seed, theta_override=1.0)
    t0 = time.perf_counter()
    rows = []
    for _ in range(episodes):
        row = envs.run_episode(env, None)
        row["wall_s"] = time.perf_counter() - t0
        rows.append(row)
    return episodes_table(rows, "informer", seed)


@single_thread
def run_baseline(
    cfg: ExperimentConfig,
    rto: Tables,
    ltv: Tables,
    progress: Progress | None = None,
    workers: int = 1,
) -> StageOutput:
    """Stage 6: plain PPO from scratch on ``PlantEnv`` and the informer alone.

    Same Table-2 hyperparameters, the same ``K`` and seeds as stage 5, the same initial
    log-std (``online.log_std_init``), the same disturbance and noise realizations. The
    table against IL-CIRL is the ``compare`` stage's. Evaluation at the same points and on
    the same held-out realizations as stage 5: plain PPO alone (mode ``agent_alone``) and
    the informer alone (``informer_alone``, the reference). ``workers`` as for
    :func:`run_online`.

    Returns
    -------
    StageOutput
        See :func:`episode_output` (methods ``ppo`` and ``informer``); blobs
        ``agent_seed<s>.zip`` and ``agent.zip`` (plain PPO, first seed).
    """
    seeds, K = cfg.online.seeds, cfg.online.episodes
    serial = workers <= 1 or len(seeds) == 1
    fn = partial(_baseline_seed, cfg, dict(rto), dict(ltv), progress if serial else None)
    out = run_in_order(
        fn, list(enumerate(seeds)), workers, _seed_progress(progress, serial, 2 * K, len(seeds))
    )
    return episode_output([r for r, _ in out], seeds=seeds, extra=[inf for _, inf in out])


@single_thread
def _baseline_seed(
    cfg: ExperimentConfig,
    rto: Tables,
    ltv: Tables,
    progress: Progress | None,
    item: tuple[int, int],
) -> tuple[SeedRun, pd.DataFrame]:
    """One seed of stage 6: plain PPO and the informer alone (``item = (index, seed)``)."""
    i, s = item
    o = cfg.online
    ctx = context(cfg, rto, ltv)
    plant, model, sim = ctx
    K, grand = o.episodes, 2 * o.episodes * len(o.seeds)
    agent = make_ppo(
        cfg, envs.PlantEnv(cfg, model, plant, sim, seed=s), s, log_std_init=o.log_std_init
    )
    run = train_seed(
        cfg,
        ctx,
        agent,
        method="ppo",
        seed=s,
        K=K,
        modes=("agent_alone", "informer_alone"),
        progress=progress,
        offset=2 * i * K,
        grand_total=grand,
    )
    informer = run_informer_alone(cfg, plant, model, sim, s, K)
    if progress is not None:
        progress(2 * (i + 1) * K, grand)
    return run, informer


#: diagnostics of PPO's updates kept as series (``ppo/<method>/seed<s>/<name>``)
DIAGNOSTICS: tuple[str, ...] = (
    "policy_gradient_loss",
    "value_loss",
    "entropy_loss",
    "approx_kl",
    "clip_fraction",
    "explained_variance",
    "std",
    "learning_rate_actor",
    "learning_rate_critic",
)


def diagnostics_series(diag: pd.DataFrame) -> pd.DataFrame:
    """The per-update diagnostics as series, step = update index."""
    if diag.empty:
        return pd.DataFrame(columns=["step", "metric", "value"])
    return pd.concat(
        [
            long_series(g, "update", f"ppo/{m}/seed{s}/", [c for c in DIAGNOSTICS if c in g])
            for (m, s), g in diag.groupby(["method", "seed"], sort=False)
        ],
        ignore_index=True,
    )


def continuation_metrics(cont: pd.DataFrame) -> dict[str, float]:
    """Means over seeds and continuation batches per (method, mode) of the main metrics."""
    if cont.empty:
        return {}
    out: dict[str, float] = {}
    for (method, mode), g in cont.groupby(["method", "mode"], sort=False):
        for c in ("mse_tracked", "econ_cost", "product_final"):
            out[f"{method}_continuation_{mode}_{c}"] = float(g[c].mean())
        for c in ("violations", "fallbacks"):
            out[f"{method}_continuation_{mode}_{c}_sum"] = float(g[c].sum())
    return out


def episode_output(  # long: its numpydoc docstring
    runs: list[SeedRun],
    *,
    seeds: tuple[int, ...],
    extra: list[pd.DataFrame] | None = None,
) -> StageOutput:
    """The stage output of per-seed training runs (and extra per-episode tables).

    Tables ``episodes`` (method, seed, episode, metrics, wall time), ``comparison``
    (:func:`ilcirl_core.metrics.window_stats`), ``trajectories`` (per step), ``evaluation``
    (per seed, training episode and mode) and ``evaluation_episodes`` (its per-episode
    rows), ``continuation`` (the evaluation on the continuation of the training stream),
    ``diagnostics`` (PPO's per-update training diagnostics) and ``promotion`` (per seed: the
    training episode of the stored agent and why); series of the training metrics
    (``<method>/seed<s>/<m>``), of the evaluation (``eval/<method>/<mode>/seed<s>/<m>``,
    step = training episode) and of the diagnostics (``ppo/<method>/seed<s>/<name>``,
    step = update); blobs ``agent_seed<s>.zip`` (the stored agent), ``agent_last_seed<s>.zip``
    and ``agent.zip`` (the first seed's stored agent).
    """
    episodes = pd.concat([r.episodes for r in runs] + list(extra or []), ignore_index=True)
    comp = window_stats(episodes, ["method"], COMPARISON_METRICS)
    parts = [
        long_series(
            g, "episode", f"{method}/seed{seed}/", [c for c in COMPARISON_METRICS if c in g]
        )
        for (method, seed), g in episodes.groupby(["method", "seed"], sort=False)
    ]
    metrics: dict[str, float] = {k: v for r in runs for k, v in r.times.items()}
    sel = comp[comp["metric"].isin(["mse_tracked", "theta_mean", "fallbacks"])]
    for rec in sel.to_dict("records"):
        metrics[f"{rec['method']}_{rec['metric']}_{rec['window']}"] = float(rec["mean"])
    for method, g in episodes.groupby("method", sort=False):  # informer QP events, all seeds
        metrics[f"{method}_fallbacks_total"] = float(g["fallbacks"].sum())
    raw_eval = pd.concat([r.evaluation for r in runs], ignore_index=True)
    ev_table, ev_series, ev_metrics = evaluation_outputs(raw_eval)
    metrics |= ev_metrics
    cont = pd.concat([r.continuation for r in runs], ignore_index=True)
    metrics |= continuation_metrics(cont)
    diag = pd.concat([r.diagnostics for r in runs], ignore_index=True)
    blobs = {f"agent_seed{s}.zip": r.agent for s, r in zip(seeds, runs, strict=True)}
    blobs |= {f"agent_last_seed{s}.zip": r.last_agent for s, r in zip(seeds, runs, strict=True)}
    blobs["agent.zip"] = runs[0].agent
    promotion = pd.DataFrame([r.promotion for r in runs])
    for rec in promotion.to_dict("records"):
        metrics[f"{rec['method']}_promoted_episode_seed{rec['seed']}"] = float(rec["episode"])
    return StageOutput(
        tables={
            "episodes": episodes,
            "comparison": comp,
            "trajectories": pd.concat([r.trajectories for r in runs], ignore_index=True),
            "evaluation": ev_table,
            "evaluation_episodes": raw_eval,
            "continuation": cont,
            "diagnostics": diag,
            "promotion": promotion,
        },
        metrics=metrics,
        series=pd.concat([*parts, ev_series, diagnostics_series(diag)], ignore_index=True),
        blobs=blobs,
        summary=dict(metrics),
    )
