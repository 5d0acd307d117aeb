"""Stage 5 per environment step against the same PPO on a trivial 40-step env, in one run.

The floor: Table-2 PPO (same networks, n_steps, minibatch, epochs) learning on an env whose
step costs nothing (4 observations, 1 action, 40 steps). Stage 5 adds the plant, the
informer (Kalman filter + QP per step), the fusion and the episode bookkeeping; its
per-step time is measured from its own training wall time (evaluation episodes excluded),
PPO updates included in both.

Run: ``.venv/bin/python benchmarks/bench_online.py [--episodes K] [--config configs/paper.yaml]``
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

from ilcirl_core import stages
from ilcirl_core.config import ExperimentConfig, load_config
from ilcirl_core.rl import spaces
from ilcirl_core.rl.ppo import make_ppo
from ilcirl_core.rl.threads import torch_threads, unchecked_distributions

ROOT = Path(__file__).resolve().parents[1]


class TrivialEnv(gym.Env[np.ndarray, np.ndarray]):
    """40 steps of a constant observation; the reward is minus the squared action."""

    def __init__(self, steps: int) -> None:
        self.observation_space = gym.spaces.Box(-10, 10, shape=(4,), dtype=np.float32)
        self.action_space = spaces.raw_action_space(1)
        self.steps, self.t = steps, 0
        self._obs = np.zeros(4, np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.t = 0
        return self._obs, {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.t += 1
        return self._obs, -(float(action[0]) ** 2), False, self.t >= self.steps, {}


def floor_per_step(cfg: ExperimentConfig, episodes: int) -> float:
    """Seconds per env step of Table-2 PPO on :class:`TrivialEnv`, updates included."""
    agent = make_ppo(cfg, TrivialEnv(cfg.time.steps), seed=0, log_std_init=-3.0)
    steps = episodes * cfg.time.steps
    t0 = time.perf_counter()
    with unchecked_distributions():  # as the stages train (ilcirl_core.rl.threads)
        agent.learn(total_timesteps=steps)
    return (time.perf_counter() - t0) / steps


def stage5_per_step(cfg: ExperimentConfig, episodes: int) -> tuple[float, float]:
    """Seconds per env step of stage 5: training only, and with its evaluation episodes."""
    rto = stages.run_rto(cfg)
    ltv = stages.run_ltv(cfg, rto.tables)
    pre = stages.run_pretrain(cfg, rto.tables, ltv.tables)
    t0 = time.perf_counter()
    out = stages.run_online(cfg, rto.tables, ltv.tables, pre.blobs, pretrain=pre.tables)
    total = time.perf_counter() - t0
    steps = episodes * cfg.time.steps
    train = out.metrics[f"ilcirl_wall_s_seed{cfg.online.seeds[0]}"]
    return train / steps, total / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(ROOT / "configs" / "paper.yaml"))
    parser.add_argument("--episodes", type=int, default=200, help="K (default 200)")
    args = parser.parse_args()
    overrides = [
        f"online.episodes={args.episodes}",
        "online.seeds=[0]",
        "pretrain.episodes=2",
        "pretrain.bc_batches=5",
    ]
    cfg = load_config(args.config, overrides)
    load0 = os.getloadavg()
    with torch_threads(1):
        floor = floor_per_step(cfg, args.episodes)
        train, total = stage5_per_step(cfg, args.episodes)
    print(f"machine load (1, 5, 15 min) before: {load0}, after: {os.getloadavg()}")
    print(f"K = {args.episodes} episodes of {cfg.time.steps} steps, Table-2 PPO")
    print(f"trivial env + PPO, per step              : {floor * 1e3:8.3f} ms")
    print(f"stage 5 training, per step               : {train * 1e3:8.3f} ms")
    print(f"stage 5 with its evaluation, per step    : {total * 1e3:8.3f} ms")
    print(f"ratio stage 5 training / floor           : {train / floor:8.2f}x")


if __name__ == "__main__":
    main()
