"""The training loop: exactly K episodes per seed, with evaluation points in between.

:func:`train_seed` is the one per-seed loop of stage 5 (IL-CIRL on the fusion env) and
stage 6 (plain PPO on the plant env): evaluation before the first episode and at every
evaluation point, ``K`` training episodes through SB3's ``learn``, and the tables of the run.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from stable_baselines3.common.callbacks import BaseCallback

from ilcirl_core.config import ExperimentConfig
from ilcirl_core.ltv import LTVModel
from ilcirl_core.plant import BatchPlant
from ilcirl_core.rl.agent_io import load_agent, save_agent
from ilcirl_core.rl.evaluation import EVAL_MODES, TrainingEvaluator, evaluate_continuation
from ilcirl_core.rl.ppo import IlcirlPPO
from ilcirl_core.simulate import Simulator

#: progress callback: (done, total)
Progress = Callable[[int, int], None]


class EpisodeCollector(BaseCallback):
    """SB3 callback: collect ``info["episode_metrics"]`` and stop after ``total`` episodes.

    Parameters
    ----------
    total
        Episodes to run; training stops when the last one ends (after the PPO update, if it
        completes a rollout; see Notes).
    progress
        Optional ``(done, total)`` callback.
    offset, grand_total
        Added to ``done`` / used as ``total`` in the progress calls (several runs per stage).
    on_episode
        Called with the number of finished episodes after each one (e.g. to run evaluation
        episodes between training episodes). Its wall time is excluded from ``wall_s``.

    Notes
    -----
    An episode that ends on the last step of a rollout is followed by the PPO update that
    learns from it, so ``on_episode`` for it runs after that update (at the next rollout's
    start, or at the end of training): the agent it sees has learnt from every finished
    episode whose rollout is complete. For the same reason a last episode that completes
    its rollout does not stop training before the update; one that ends inside a rollout
    does (PPO learns from full rollouts only, so that partial rollout is never learnt).
    """

    def __init__(
        self,
        total: int,
        progress: Progress | None = None,
        offset: int = 0,
        grand_total: int | None = None,
        on_episode: Callable[[int], None] | None = None,
    ) -> None:
        super().__init__(verbose=0)
        self.total = total
        self.progress = progress
        self.offset = offset
        self.grand_total = total if grand_total is None else grand_total
        self.on_episode = on_episode
        self.rows: list[dict[str, float]] = []
        #: per-episode step records (``ilcirl_core.rl.batch_env.BatchEnv.episode_trajectory``)
        self.trajectories: list[dict[str, np.ndarray]] = []
        #: PPO's own training diagnostics, one row per update (:meth:`_read_diagnostics`)
        self.diagnostics: list[dict[str, float]] = []
        self._last_update = 0.0
        self.t0 = time.perf_counter()
        self.paused_s = 0.0  # wall time spent in ``on_episode``
        self._after_update: list[int] = []  # episode counts whose on_episode awaits an update

    def _read_diagnostics(self) -> None:
        """Keep the ``train/*`` values SB3 recorded in its last update (policy and value
        loss, approximate KL, clip fraction, explained variance, learning rates, ...).

        SB3 records them during ``train()`` and dumps them only at the next rollout (and not
        at all after the last update); here they are read after every update, before any
        dump, so none is lost.
        """
        values = self.model.logger.name_to_value
        n = float(values.get("train/n_updates", self._last_update))
        if n == self._last_update:
            return
        self._last_update = n
        row = {"update": float(len(self.diagnostics) + 1), "episodes": float(len(self.rows))}
        row["timesteps"] = float(self.model.num_timesteps)
        row |= {
            k.removeprefix("train/"): float(v) for k, v in values.items() if k.startswith("train/")
        }
        self.diagnostics.append(row)

    def _on_rollout_start(self) -> None:
        self._read_diagnostics()
        self._run_after_update()

    def _on_training_end(self) -> None:
        self._read_diagnostics()
        self._run_after_update()

    def _run_on_episode(self, n: int) -> None:
        if self.on_episode is not None:
            t0 = time.perf_counter()
            self.on_episode(n)
            self.paused_s += time.perf_counter() - t0

    def _run_after_update(self) -> None:
        pending, self._after_update = self._after_update, []
        for n in pending:
            self._run_on_episode(n)

    def _on_step(self) -> bool:
        # this step completes the rollout: PPO's update follows before the next step
        completes = self.locals["n_steps"] + 1 >= self.locals["n_rollout_steps"]
        for info in self.locals["infos"]:
            if "episode_metrics" in info and len(self.rows) < self.total:
                row = dict(info["episode_metrics"])
                row["wall_s"] = time.perf_counter() - self.t0 - self.paused_s
                self.rows.append(row)
                if "episode_trajectory" in info:
                    self.trajectories.append(info["episode_trajectory"])
                if self.progress is not None:
                    self.progress(self.offset + len(self.rows), self.grand_total)
                if completes:
                    self._after_update.append(len(self.rows))
                else:
                    self._run_on_episode(len(self.rows))
        return len(self.rows) < self.total or completes


def train_episodes(
    agent: IlcirlPPO,
    episodes: int,
    steps: int,
    progress: Progress | None = None,
    offset: int = 0,
    grand_total: int | None = None,
    on_episode: Callable[[int], None] | None = None,
) -> EpisodeCollector:
    """Train ``agent`` on its env for exactly ``episodes`` episodes.

    ``on_episode(n)`` runs after the ``n``-th finished episode: inside the rollout, or after
    the PPO update when that episode completes a rollout (:class:`EpisodeCollector`); it
    must not touch the agent's training state.

    Returns
    -------
    EpisodeCollector
        Its ``rows`` (per-episode metrics), ``trajectories`` (per-step records) and
        ``diagnostics`` (PPO's per-update training diagnostics).
    """
    cb = EpisodeCollector(episodes, progress, offset, grand_total, on_episode)
    # SB3 stops at this many steps only after a complete rollout's update, i.e. when the
    # last episode completes one; otherwise the callback stops inside the last rollout
    agent.learn(total_timesteps=episodes * steps, callback=cb)
    if len(cb.rows) != episodes:
        raise RuntimeError(
            f"training ran {len(cb.rows)} episodes instead of {episodes}: its env's episodes "
            f"must take exactly {steps} steps"
        )
    return cb


def trajectory_table(
    trajectories: list[dict[str, np.ndarray]], method: str, seed: int, dt: float
) -> pd.DataFrame:
    """Wide per-step table ``method, seed, episode, step, t, <states>, <step records>``.

    Episodes are numbered from 1 in the order given; ``t`` is in the plant's time unit.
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
                "t": np.arange(n) * dt,
            }
        )
        for key, val in tr.items():
            df[key] = np.asarray(val, float)
        parts.append(df)
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()


def episodes_table(rows: list[dict[str, float]], method: str, seed: int) -> pd.DataFrame:
    """Per-episode metrics ``method, seed, episode, ...`` (episodes numbered from 1)."""
    df = pd.DataFrame(rows)
    df["episode"] = np.arange(1, len(df) + 1, dtype=np.int64)
    df.insert(0, "seed", np.int64(seed))
    df.insert(0, "method", method)
    return df


@dataclass(frozen=True)
class SeedRun:
    """The outcome of :func:`train_seed` for one seed.

    Attributes
    ----------
    episodes
        Per-episode training metrics (:func:`episodes_table`).
    trajectories
        Per-step records of every training episode (:func:`trajectory_table`).
    evaluation
        Per-episode rows of the evaluation points (:class:`TrainingEvaluator`).
    continuation
        Per-episode rows of the evaluation on the continuation of the training stream.
    diagnostics
        PPO's training diagnostics, one row per update.
    agent
        The agent the stage stores (SB3 zip): the promoted one, or the last.
    last_agent
        The agent after the last training episode.
    promotion
        ``episode`` (training episodes done when the stored agent was evaluated) and the
        ``reason`` it was chosen.
    times
        ``<method>_wall_s_seed<s>`` (training) and ``<method>_eval_wall_s_seed<s>``.
    """

    episodes: pd.DataFrame
    trajectories: pd.DataFrame
    evaluation: pd.DataFrame
    continuation: pd.DataFrame
    diagnostics: pd.DataFrame
    agent: bytes
    last_agent: bytes
    promotion: dict[str, Any]
    times: dict[str, float]


def train_seed(  # long: its numpydoc docstring
    cfg: ExperimentConfig,
    context: tuple[BatchPlant, LTVModel, Simulator],
    agent: IlcirlPPO,
    *,
    method: str,
    seed: int,
    K: int,
    modes: tuple[str, ...] = EVAL_MODES,
    progress: Progress | None = None,
    offset: int = 0,
    grand_total: int | None = None,
) -> SeedRun:
    """Train ``agent`` (on its own env) for ``K`` episodes, evaluating at the points.

    Parameters
    ----------
    cfg
        Reads ``online.eval_every`` and ``online.eval_episodes``.
    context
        ``(plant, model, sim)``: the controller's plant model, the LTV model and the true
        plant's simulator, for the evaluation episodes.
    agent
        The PPO agent, already set up on its training env.
    method, seed
        Labels of the rows; ``seed`` also seeds the held-out evaluation realizations.
    K
        Training episodes.
    modes
        Evaluation modes (:data:`ilcirl_core.rl.evaluation.EVAL_MODES`).
    progress, offset, grand_total
        Progress reporting across several runs of one stage.
    """
    plant, model, sim = context
    evaluator = TrainingEvaluator(
        cfg, plant, model, sim, agent, method=method, seed=seed, K=K, modes=modes
    )
    t0 = time.perf_counter()
    evaluator(0)
    eval_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    cb = train_episodes(agent, K, model.N, progress, offset, grand_total, on_episode=evaluator)
    wall = time.perf_counter() - t0
    train_s = wall - cb.paused_s  # the last update included, the evaluations not
    last = save_agent(agent)
    stored, promotion = _promoted(cfg, evaluator, last, K)
    t0 = time.perf_counter()
    continuation = _continuation(cfg, agent, stored if promotion["episode"] != K else None, modes)
    eval_s += time.perf_counter() - t0
    tag = {"method": method, "seed": np.int64(seed)}
    return SeedRun(
        episodes=episodes_table(cb.rows, method, seed),
        trajectories=trajectory_table(cb.trajectories, method, seed, cfg.dt),
        evaluation=evaluator.frame(),
        continuation=pd.DataFrame([{**tag, **r} for r in continuation]),
        diagnostics=pd.DataFrame([{**tag, **r} for r in cb.diagnostics]),
        agent=stored,
        last_agent=last,
        promotion={**tag, **promotion},
        times={
            f"{method}_wall_s_seed{seed}": train_s,
            f"{method}_eval_wall_s_seed{seed}": eval_s + wall - train_s,
        },
    )


def _promoted(
    cfg: ExperimentConfig, evaluator: TrainingEvaluator, last: bytes, K: int
) -> tuple[bytes, dict[str, Any]]:
    """The agent to store (``online.promotion``) and why."""
    best = evaluator.best
    if cfg.online.promotion == "last" or best is None:
        why = "online.promotion = last" if best else "no agent_alone evaluation"
        return last, {"episode": K, "reason": why}
    viol, fall, over, mse = best.score
    what = (
        "the starting agent (before any training episode)"
        if best.episode == 0
        else f"the agent after {best.episode} training episodes"
    )
    reason = (
        f"{what} has the best agent-alone evaluation of {len(evaluator.points)} points "
        f"(violations {viol:g}, fallbacks {fall:g}, "
        f"{'above' if over else 'within'} the cost budget, tracking MSE {mse:.4g})"
    )
    return best.agent, {"episode": best.episode, "reason": reason, "score_mse": mse}


def _continuation(
    cfg: ExperimentConfig,
    agent: IlcirlPPO,
    promoted: bytes | None,
    modes: tuple[str, ...],
) -> list[dict[str, Any]]:
    """The stored agent (``agent_alone``), the last one if another was promoted
    (``last_agent_alone``) and the informer, on the training stream's next
    ``online.continuation_episodes`` batches (:func:`evaluate_continuation`)."""
    n = cfg.online.continuation_episodes
    if n == 0 or "agent_alone" not in modes:
        return []
    env = agent.get_env().envs[0].unwrapped  # type: ignore[union-attr]
    agents: dict[str, Any] = {"agent_alone": agent}
    if promoted is not None:
        agents = {"agent_alone": load_agent(promoted), "last_agent_alone": agent}
    return evaluate_continuation(cfg, env, agents, episodes=n)
