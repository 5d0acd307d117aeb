"""Pure stage functions of the RL part: pretraining (4), online fusion (5), baseline (6).

Same contract as :mod:`ilcirl_core.stages`: config + upstream tables in, a
:class:`~ilcirl_core.stages.StageOutput` out (tables, scalar metrics, a long
``(step, metric, value)`` series, binary blobs such as SB3 zips, a JSON-ready summary). No
files, no printing; ``progress(done, total)`` is called as work completes.

Seeds. Stage 4 uses ``cfg.seed`` (PPO init and sampling, realizations of the pretraining
stream; the imitation error is measured on a held-out stream). Stages 5 and 6 run once per
seed ``s`` in ``online.seeds``; PPO is seeded with ``s`` and the environments' first reset
is ``reset(seed=s)``, so the IL-CIRL agent, plain PPO and the informer alone see the same
disturbance and noise realizations episode by episode.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
import pandas as pd
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback

from ilcirl_core import agents, envs, stages
from ilcirl_core.config import ExperimentConfig
from ilcirl_core.ltv import LTVModel
from ilcirl_core.plant import BatchPlant
from ilcirl_core.simulate import Simulator
from ilcirl_core.stages import Progress, StageOutput, Tables

#: top-level config fields each RL stage reads (merge into ``stages.STAGE_READS``)
RL_STAGE_READS: dict[str, tuple[str, ...]] = {
    "pretrain": ("reactor", "time", "rto", "disturbance", "ilc", "ppo", "pretrain", "seed"),
    "online": ("reactor", "time", "rto", "disturbance", "ilc", "ppo", "online"),
    "baseline": ("reactor", "time", "rto", "disturbance", "ilc", "ppo", "online"),
}

#: metrics of the comparison table and its episode windows
COMPARISON_METRICS: tuple[str, ...] = (
    "mse_T",
    "mse_state",
    "CB_final",
    "econ_cost",
    "violations",
    "return",
    "theta_mean",
    "imitation_mean",
    "fallbacks",
)
WINDOWS: tuple[tuple[str, int], ...] = (("first_1", 1), ("first_10", 10), ("last_100", -100))


# --------------------------------------------------------------------------- helpers
_F = TypeVar("_F", bound=Callable[..., Any])


def _single_thread(fn: _F) -> _F:
    """Run a stage with one torch thread (tiny networks on a shared CPU)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with agents.torch_threads(1):
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


class EpisodeCollector(BaseCallback):
    """SB3 callback: collect ``info["episode_metrics"]`` and stop after ``total`` episodes.

    Parameters
    ----------
    total
        Episodes to run; training stops as soon as the last one ends.
    progress
        Optional ``(done, total)`` callback.
    offset, grand_total
        Added to ``done`` / used as ``total`` in the progress calls (several runs per stage).
    """

    def __init__(
        self,
        total: int,
        progress: Progress | None = None,
        offset: int = 0,
        grand_total: int | None = None,
    ) -> None:
        super().__init__(verbose=0)
        self.total = total
        self.progress = progress
        self.offset = offset
        self.grand_total = total if grand_total is None else grand_total
        self.rows: list[dict[str, float]] = []
        #: per-episode step records (``envs._BatchEnv.episode_trajectory``)
        self.trajectories: list[dict[str, np.ndarray]] = []
        self.t0 = time.perf_counter()

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            if "episode_metrics" in info and len(self.rows) < self.total:
                row = dict(info["episode_metrics"])
                row["wall_s"] = time.perf_counter() - self.t0
                self.rows.append(row)
                if "episode_trajectory" in info:
                    self.trajectories.append(info["episode_trajectory"])
                if self.progress is not None:
                    self.progress(self.offset + len(self.rows), self.grand_total)
        return len(self.rows) < self.total


def train_episodes(
    agent: agents.IlcirlPPO,
    episodes: int,
    steps: int,
    progress: Progress | None = None,
    offset: int = 0,
    grand_total: int | None = None,
    trajectories: list[dict[str, np.ndarray]] | None = None,
) -> list[dict[str, float]]:
    """Train ``agent`` on its env for exactly ``episodes`` episodes; per-episode metrics.

    If ``trajectories`` is given, each episode's step record is appended to it.
    """
    cb = EpisodeCollector(episodes, progress, offset, grand_total)
    agent.learn(total_timesteps=episodes * steps + agent.n_steps, callback=cb)
    if trajectories is not None:
        trajectories.extend(cb.trajectories)
    return cb.rows


def trajectory_table(
    trajectories: list[dict[str, np.ndarray]], method: str, seed: int, dt_h: float
) -> pd.DataFrame:
    """Wide per-step table ``method, seed, episode, step, t, states, u, u_ilc, a, theta``.

    Episodes are numbered from 1 in the order given; ``t`` is in hours.
    """
    parts = []
    for i, tr in enumerate(trajectories, start=1):
        n = len(next(iter(tr.values())))
        df = pd.DataFrame(
            {
                "method": method,
                "seed": np.int64(seed),
                "episode": np.int64(i),
                "step": np.arange(n, dtype=np.int32),
                "t": np.arange(n) * dt_h,
            }
        )
        for key, val in tr.items():
            df[key] = np.asarray(val, float)
        parts.append(df)
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()


def _context(
    cfg: ExperimentConfig, rto: Tables, ltv: Tables
) -> tuple[BatchPlant, LTVModel, Simulator]:
    plant = stages.model_plant(cfg)
    model = stages.ltv_from_tables(plant, rto, ltv)
    sim = stages.make_simulator(cfg, stages.true_plant(cfg))
    return plant, model, sim


def _series(df: pd.DataFrame, step_col: str, prefix: str, cols: list[str]) -> pd.DataFrame:
    parts = [
        pd.DataFrame(
            {
                "step": df[step_col].astype("int64"),
                "metric": f"{prefix}{c}",
                "value": df[c].astype("float64"),
            }
        )
        for c in cols
    ]
    return pd.concat(parts, ignore_index=True)


def evaluate_imitation(
    cfg: ExperimentConfig,
    plant: BatchPlant,
    model: LTVModel,
    policy: Any,
    episodes: int,
) -> dict[str, float]:
    """Deterministic imitation error on held-out pretraining realizations.

    The informer drives the LTV model (Algorithm 1); the agent acts deterministically and its
    clipped flow is compared with ``u_ILC`` at every step. A fresh informer starts at
    ``reset(seed=cfg.seed)`` on :data:`envs.PRETRAIN_EVAL_STREAM`.
    """
    env = envs.PretrainEnv(cfg, model, plant, seed=cfg.seed, stream=envs.PRETRAIN_EVAL_STREAM)
    errs: list[float] = []
    obs, info = env.reset(seed=cfg.seed)
    for _ in range(episodes):
        done = False
        while not done:
            if isinstance(policy, BaseAlgorithm):
                act, _ = policy.predict(obs, deterministic=True)
            else:
                act = np.asarray(policy(obs), np.float32).reshape(1)
            obs, _, _, trunc, info = env.step(np.asarray(act, np.float32))
            errs.append(abs(info["a"] - info["u_ilc"]))
            done = trunc
        obs, info = env.reset()
    e = np.asarray(errs)
    return {"imitation_mae": float(e.mean()), "imitation_max": float(e.max())}


def collect_informer_pairs(
    cfg: ExperimentConfig, plant: BatchPlant, model: LTVModel, batches: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """``(obs, u_ILC)`` pairs of ``batches`` informer-driven pretraining episodes."""
    env = envs.PretrainEnv(cfg, model, plant, seed=seed)
    X: list[np.ndarray] = []
    U: list[float] = []
    obs, info = env.reset(seed=seed)
    for _ in range(batches):
        done = False
        while not done:
            X.append(obs)
            U.append(info["u_ilc_next"])
            obs, _, _, done, info = env.step(env.informer_raw_action())
        obs, info = env.reset()
    return np.asarray(X, np.float32), np.asarray(U, float)


def window_stats(episodes: pd.DataFrame, by: list[str]) -> pd.DataFrame:
    """Comparison table: per ``by`` group, metric and window, mean and spread over seeds.

    For each seed the metric is averaged over the window (first episode, first 10, last
    100); the table gives the mean, standard deviation (ddof 0), min and max of those
    per-seed values and the number of seeds.
    """
    rows: list[dict[str, Any]] = []
    for key, grp in episodes.groupby(by, sort=False):
        keyt = key if isinstance(key, tuple) else (key,)
        for metric in COMPARISON_METRICS:
            if metric not in grp:
                continue
            for wname, n in WINDOWS:
                vals = []
                for _, g in grp.groupby("seed", sort=True):
                    g = g.sort_values("episode")
                    w = g.head(n) if n > 0 else g.tail(-n)
                    vals.append(float(w[metric].mean()))
                v = np.asarray(vals)
                rows.append(
                    {
                        **dict(zip(by, keyt, strict=True)),
                        "metric": metric,
                        "window": wname,
                        "mean": float(v.mean()),
                        "std": float(v.std()),
                        "min": float(v.min()),
                        "max": float(v.max()),
                        "n_seeds": len(v),
                    }
                )
    return pd.DataFrame(rows)


# ---------------------------------------------------------------------------- stage 4
@_single_thread
def run_pretrain(
    cfg: ExperimentConfig, rto: Tables, ltv: Tables, progress: Progress | None = None
) -> StageOutput:
    """Stage 4: Algorithm 1 (PPO imitation) and behaviour cloning, compared.

    Both start from the same seeded initialization. PPO runs ``pretrain.episodes`` episodes
    of :class:`~ilcirl_core.envs.PretrainEnv`; BC regresses the policy mean on the
    ``(obs, u_ILC)`` pairs of ``pretrain.bc_batches`` informer batches. Each agent's
    deterministic imitation error is measured on ``pretrain.eval_episodes`` held-out
    batches. ``pretrain.method`` picks the agent stored as ``agent.zip``; both are also
    stored (``agent_ppo.zip``, ``agent_bc.zip``). The log-std is left as trained (PPO) or
    at its initial value (BC); stage 5 sets it to ``online.log_std_init``.

    Returns
    -------
    StageOutput
        Tables ``ppo_curve`` (per episode: stochastic imitation error, return, wall time),
        ``bc_curve`` (per epoch: MSE of the raw mean, RMSE in L/s, wall time) and
        ``comparison`` (per method: wall time, held-out imitation error).
    """
    pc = cfg.pretrain
    plant, model, _ = _context(cfg, rto, ltv)
    total = pc.episodes + pc.bc_batches + pc.bc_epochs + 1
    seed = cfg.seed

    # Algorithm 1
    env = envs.PretrainEnv(cfg, model, plant, seed=seed)
    ppo = agents.make_ppo(cfg, env, seed)
    init_eval = evaluate_imitation(cfg, plant, model, ppo, pc.eval_episodes)
    t0 = time.perf_counter()
    ptraj: list[dict[str, np.ndarray]] = []
    rows = train_episodes(ppo, pc.episodes, model.N, progress, 0, total, trajectories=ptraj)
    ppo_time = time.perf_counter() - t0
    ppo_curve = pd.DataFrame(rows)
    ppo_eval = evaluate_imitation(cfg, plant, model, ppo, pc.eval_episodes)

    # behaviour cloning of the same (seeded) initial policy
    t0 = time.perf_counter()
    X, U = collect_informer_pairs(cfg, plant, model, pc.bc_batches, seed)
    collect_time = time.perf_counter() - t0
    if progress is not None:
        progress(pc.episodes + pc.bc_batches, total)
    bc = agents.make_ppo(cfg, envs.PretrainEnv(cfg, model, plant, seed=seed), seed)
    bcres = agents.behaviour_clone(
        bc,
        X,
        U,
        pc,
        batch_size=cfg.ppo.batch_size,
        seed=seed,
        u_lb=float(plant.u_lb[0]),
        u_ub=float(plant.u_ub[0]),
    )
    bc_time = collect_time + bcres.elapsed_s[-1]
    if progress is not None:
        progress(pc.episodes + pc.bc_batches + pc.bc_epochs, total)
    bc_eval = evaluate_imitation(cfg, plant, model, bc, pc.eval_episodes)
    if progress is not None:
        progress(total, total)
    half = 0.5 * float(plant.u_ub[0] - plant.u_lb[0])
    bc_curve = pd.DataFrame(
        {
            "epoch": np.arange(1, len(bcres.loss) + 1),
            "loss_raw": bcres.loss,
            "rmse_flow": np.sqrt(bcres.loss) * half,
            "wall_s": collect_time + np.asarray(bcres.elapsed_s),
        }
    )
    comparison = pd.DataFrame(
        [
            {"method": "init", "wall_s": 0.0, "samples": 0, **init_eval},
            {
                "method": "ppo",
                "wall_s": ppo_time,
                "samples": pc.episodes * model.N,
                **ppo_eval,
            },
            {"method": "bc", "wall_s": bc_time, "samples": bcres.samples, **bc_eval},
        ]
    )
    blobs = {"agent_ppo.zip": agents.save_agent(ppo), "agent_bc.zip": agents.save_agent(bc)}
    blobs["agent.zip"] = blobs[f"agent_{pc.method}.zip"]
    ppo_curve.insert(0, "episode_index", np.arange(1, len(ppo_curve) + 1))
    series = pd.concat(
        [
            _series(ppo_curve, "episode_index", "ppo/", ["imitation_mean", "return", "wall_s"]),
            _series(bc_curve, "epoch", "bc/", ["loss_raw", "rmse_flow", "wall_s"]),
        ],
        ignore_index=True,
    )
    metrics = {
        "ppo_imitation_mae": ppo_eval["imitation_mae"],
        "bc_imitation_mae": bc_eval["imitation_mae"],
        "init_imitation_mae": init_eval["imitation_mae"],
        "ppo_wall_s": ppo_time,
        "bc_wall_s": bc_time,
    }
    return StageOutput(
        tables={
            "ppo_curve": ppo_curve,
            "bc_curve": bc_curve,
            "comparison": comparison,
            "trajectories": trajectory_table(ptraj, "ppo_pretrain", seed, cfg.dt_h),
        },
        metrics=metrics,
        series=series,
        blobs=blobs,
        summary={"method": pc.method, **metrics},
    )


# ---------------------------------------------------------------------------- stage 5
def _episodes_table(rows: list[dict[str, float]], method: str, seed: int) -> pd.DataFrame:
    df = pd.DataFrame(rows)
    df.insert(0, "episode_index", np.arange(1, len(df) + 1, dtype=np.int64))
    df.insert(0, "seed", np.int64(seed))
    df.insert(0, "method", method)
    df["episode"] = df["episode_index"]
    return df.drop(columns=["episode_index"])


@_single_thread
def run_online(
    cfg: ExperimentConfig,
    rto: Tables,
    ltv: Tables,
    pretrain_blobs: dict[str, bytes],
    progress: Progress | None = None,
) -> StageOutput:
    """Stage 5: Algorithm 2, the pretrained agent on ``OnlineFusionEnv`` for K episodes.

    Per seed in ``online.seeds``: a Table-2 PPO seeded with ``s`` gets the pretrained
    policy weights (``pretrain_blobs["agent.zip"]``), its log-std set to
    ``online.log_std_init``, and trains for exactly ``K = online.episodes`` episodes (fresh
    optimizer state). θ follows Eq. 44 with the episode index.

    Returns
    -------
    StageOutput
        Table ``episodes`` (method, seed, episode, metrics, wall time) and ``comparison``
        (window statistics); blobs ``agent_seed<s>.zip`` and ``agent.zip`` (first seed).
    """
    o = cfg.online
    plant, model, sim = _context(cfg, rto, ltv)
    pre = agents.load_agent(pretrain_blobs["agent.zip"])
    K, grand = o.episodes, o.episodes * len(o.seeds)
    tables: list[pd.DataFrame] = []
    traj_tables: list[pd.DataFrame] = []
    blobs: dict[str, bytes] = {}
    times: dict[str, float] = {}
    for i, s in enumerate(o.seeds):
        env = envs.OnlineFusionEnv(cfg, model, plant, sim, seed=s, K=K)
        agent = agents.make_ppo(cfg, env, s, log_std_init=o.log_std_init)
        agent.policy.load_state_dict(pre.policy.state_dict())
        agents.set_log_std(agent, o.log_std_init)
        t0 = time.perf_counter()
        trajs: list[dict[str, np.ndarray]] = []
        rows = train_episodes(agent, K, model.N, progress, i * K, grand, trajectories=trajs)
        times[f"wall_s_seed{s}"] = time.perf_counter() - t0
        tables.append(_episodes_table(rows, "ilcirl", s))
        traj_tables.append(trajectory_table(trajs, "ilcirl", s, cfg.dt_h))
        blobs[f"agent_seed{s}.zip"] = agents.save_agent(agent)
    blobs["agent.zip"] = blobs[f"agent_seed{o.seeds[0]}.zip"]
    episodes = pd.concat(tables, ignore_index=True)
    return _episode_output(episodes, blobs, times, pd.concat(traj_tables, ignore_index=True))


def _episode_output(
    episodes: pd.DataFrame,
    blobs: dict[str, bytes],
    times: dict[str, float],
    trajectories: pd.DataFrame | None = None,
) -> StageOutput:
    comp = window_stats(episodes, ["method"])
    parts = []
    for (method, seed), g in episodes.groupby(["method", "seed"], sort=False):
        cols = [c for c in COMPARISON_METRICS if c in g]
        parts.append(_series(g, "episode", f"{method}/seed{seed}/", cols))
    metrics: dict[str, float] = dict(times)
    for _, r in comp[comp["metric"].isin(["mse_T", "theta_mean"])].iterrows():
        metrics[f"{r['method']}_{r['metric']}_{r['window']}"] = float(r["mean"])
    return StageOutput(
        tables={"episodes": episodes, "comparison": comp}
        | ({} if trajectories is None else {"trajectories": trajectories}),
        metrics=metrics,
        series=pd.concat(parts, ignore_index=True),
        blobs=blobs,
        summary=dict(metrics),
    )


# ---------------------------------------------------------------------------- stage 6
def run_informer_alone(
    cfg: ExperimentConfig,
    plant: BatchPlant,
    model: LTVModel,
    sim: Simulator,
    seed: int,
    episodes: int,
) -> list[dict[str, float]]:
    """The informer alone (θ = 1) on the stage-5/6 realizations of ``seed``."""
    env = envs.OnlineFusionEnv(cfg, model, plant, sim, seed=seed, theta_override=1.0)
    t0 = time.perf_counter()
    rows = []
    for _ in range(episodes):
        row = envs.run_episode(env, None)
        row["wall_s"] = time.perf_counter() - t0
        rows.append(row)
    return rows


@_single_thread
def run_baseline(
    cfg: ExperimentConfig,
    rto: Tables,
    ltv: Tables,
    progress: Progress | None = None,
    online_tables: Tables | None = None,
) -> StageOutput:
    """Stage 6: plain PPO from scratch on ``PlantEnv`` and the informer alone.

    Same Table-2 hyperparameters, the same ``K`` and seeds as stage 5, the same initial
    log-std (``online.log_std_init``), the same disturbance and noise realizations. With
    ``online_tables`` (stage 5's tables) the comparison table also holds IL-CIRL.

    Returns
    -------
    StageOutput
        Tables ``episodes`` (methods ``ppo`` and ``informer``, plus ``ilcirl`` if given) and
        ``comparison``; blobs ``agent_seed<s>.zip`` and ``agent.zip`` (plain PPO).
    """
    o = cfg.online
    plant, model, sim = _context(cfg, rto, ltv)
    K, grand = o.episodes, 2 * o.episodes * len(o.seeds)
    tables: list[pd.DataFrame] = []
    traj_tables: list[pd.DataFrame] = []
    blobs: dict[str, bytes] = {}
    times: dict[str, float] = {}
    done = 0
    for s in o.seeds:
        env = envs.PlantEnv(cfg, model, plant, sim, seed=s)
        agent = agents.make_ppo(cfg, env, s, log_std_init=o.log_std_init)
        t0 = time.perf_counter()
        trajs: list[dict[str, np.ndarray]] = []
        rows = train_episodes(agent, K, model.N, progress, done, grand, trajectories=trajs)
        times[f"ppo_wall_s_seed{s}"] = time.perf_counter() - t0
        traj_tables.append(trajectory_table(trajs, "ppo", s, cfg.dt_h))
        done += K
        tables.append(_episodes_table(rows, "ppo", s))
        blobs[f"agent_seed{s}.zip"] = agents.save_agent(agent)
        t0 = time.perf_counter()
        irows = run_informer_alone(cfg, plant, model, sim, s, K)
        times[f"informer_wall_s_seed{s}"] = time.perf_counter() - t0
        done += K
        if progress is not None:
            progress(done, grand)
        tables.append(_episodes_table(irows, "informer", s))
    blobs["agent.zip"] = blobs[f"agent_seed{o.seeds[0]}.zip"]
    if online_tables is not None:
        tables.insert(0, online_tables["episodes"])
    episodes = pd.concat(tables, ignore_index=True)
    return _episode_output(episodes, blobs, times, pd.concat(traj_tables, ignore_index=True))
