"""Stage 5 per environment step against the same PPO on a trivial 40-step env, in one run.

The floor: Table-2 PPO (same networks, n_steps, minibatch, epochs) learning on an env whose
step costs nothing (4 observations, 1 action, 40 steps). Stage 5 adds the plant, the
informer (Kalman filter + QP per step), the fusion, the shield, the episode bookkeeping and
(with the hand-over options of the paper config) the imitation and replay terms of every
update; its time is measured from its own training wall time (evaluation episodes
excluded). Its environment is also timed on its own, with the informer's proposal plus
noise as the action and no PPO between the steps.

The two runs do not update equally often: the floor updates after every ``n_steps`` steps,
stage 5 stops after its K-th episode, so the last, partial rollout has no update (3 updates
in 8000 steps at K = 200, against the floor's 4 in 8192). Every PPO update is therefore
timed on its own, and each run is printed as its rollout time per step plus its update
time per ``n_steps`` steps: the cost per step of a long run, PPO updates included, which is
what the ratio compares. The raw per-step times are printed too.

The host's speed drifts by tens of percent within a minute (the same pair of runs gave
1.14× and 1.66× a minute apart on one machine), and the two runs of a pair follow each
other, so ``--repeat N`` runs N pairs, every other pair with stage 5 first, and prints each
pair's ratio, the median of the pairs' ratios and the ratio of the medians.

Run: ``.venv/bin/python benchmarks/bench_online.py [--episodes K] [--repeat N]
[--config configs/paper.yaml] [--set KEY=VALUE ...]``
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

from ilcirl_core import stages
from ilcirl_core.config import ExperimentConfig, load_config
from ilcirl_core.rl import spaces
from ilcirl_core.rl.ppo import IlcirlPPO, make_ppo
from ilcirl_core.rl.threads import torch_threads, unchecked_distributions
from ilcirl_core.stages import Tables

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


@dataclass
class Timing:
    """One training run: wall seconds (evaluation excluded), env steps, and the seconds of
    each PPO update in it."""

    wall: float
    steps: int
    updates: list[float]

    def per_step(self) -> float:
        """Seconds per step as measured."""
        return self.wall / self.steps

    def rollout_per_step(self) -> float:
        """Seconds per step outside the updates."""
        return (self.wall - sum(self.updates)) / self.steps

    def long_run_per_step(self, n_steps: int) -> float:
        """Seconds per step with one update every ``n_steps`` steps."""
        return self.rollout_per_step() + statistics.median(self.updates) / n_steps


@contextlib.contextmanager
def timed_updates() -> Iterator[list[float]]:
    """The seconds of every ``IlcirlPPO.train`` call (one PPO update) made meanwhile."""
    found: list[float] = []
    train = IlcirlPPO.train

    def timed(self: IlcirlPPO) -> None:
        t0 = time.perf_counter()
        train(self)
        found.append(time.perf_counter() - t0)

    IlcirlPPO.train = timed  # type: ignore[method-assign]
    try:
        yield found
    finally:
        IlcirlPPO.train = train  # type: ignore[method-assign]


def floor_run(cfg: ExperimentConfig, episodes: int) -> Timing:
    """Table-2 PPO on :class:`TrivialEnv` for ``episodes`` episodes."""
    agent = make_ppo(cfg, TrivialEnv(cfg.time.steps), seed=0, log_std_init=-3.0)
    steps = episodes * cfg.time.steps
    with timed_updates() as updates, unchecked_distributions():  # as the stages train
        t0 = time.perf_counter()
        agent.learn(total_timesteps=steps)
        wall = time.perf_counter() - t0
    return Timing(wall, int(agent.num_timesteps), updates)


def env_alone_per_step(cfg: ExperimentConfig, episodes: int, rto: Tables, ltv: Tables) -> float:
    """Seconds per step of stage 5's environment on its own (no PPO in between): the
    informer's proposal plus a little noise as the action, resets included."""
    from ilcirl_core.rl.envs import OnlineFusionEnv
    from ilcirl_core.stages.ltv import context

    plant, model, sim = context(cfg, rto, ltv)
    env = OnlineFusionEnv(cfg, model, plant, sim, seed=0, K=episodes, teacher=True)
    rng = np.random.default_rng(0)
    _, info = env.reset(seed=0)
    steps = 0
    t0 = time.perf_counter()
    for _ in range(episodes):
        truncated = False
        while not truncated:
            raw = spaces.raw_from_input(info["u_ilc_next"], env.u_lb, env.u_ub)
            raw = raw + 0.01 * rng.standard_normal(raw.shape)
            _, _, _, truncated, info = env.step(raw.astype(np.float32))
            steps += 1
        _, info = env.reset()
    return (time.perf_counter() - t0) / steps


def stage5_run(
    cfg: ExperimentConfig, episodes: int, rto: Tables, ltv: Tables
) -> tuple[Timing, float]:
    """Stage 5's training, and its wall time with its evaluation episodes."""
    pre = stages.run_pretrain(cfg, rto, ltv)
    with timed_updates() as updates:
        t0 = time.perf_counter()
        out = stages.run_online(cfg, rto, ltv, pre.blobs, pretrain=pre.tables)
        total = time.perf_counter() - t0
    train = out.metrics[f"ilcirl_wall_s_seed{cfg.online.seeds[0]}"]
    return Timing(train, episodes * cfg.time.steps, updates), total


def global_clip_per_minibatch(cfg: ExperimentConfig, repeat: int = 2000) -> float:
    """Seconds of SB3's global gradient clip at ``inf`` on the Table-2 policy: the call that
    stage 5's update (``train_with_imitation``) skips, and SB3's own update (the floor's)
    makes for every minibatch."""
    import torch as th

    policy = make_ppo(cfg, TrivialEnv(cfg.time.steps), seed=0).policy
    for p in policy.parameters():
        p.grad = th.randn_like(p)
    t0 = time.perf_counter()
    for _ in range(repeat):
        th.nn.utils.clip_grad_norm_(policy.parameters(), float("inf"))
    return (time.perf_counter() - t0) / repeat


def _print_run(name: str, run: Timing) -> None:
    print(
        f"  {name:18s}: {run.per_step() * 1e3:6.3f} ms per step as run ({run.steps} steps,"
        f" {len(run.updates)} updates of {statistics.median(run.updates):.2f} s);"
        f" rollout {run.rollout_per_step() * 1e3:.3f} ms per step"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(ROOT / "configs" / "paper.yaml"))
    parser.add_argument("--episodes", type=int, default=200, help="K (default 200)")
    parser.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="pairs of runs (floor and stage 5); every other pair runs stage 5 first (default 1)",
    )
    parser.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="config overrides for both runs, e.g. online.shield=false",
    )
    args = parser.parse_args()
    if args.repeat < 1:
        parser.error(f"--repeat {args.repeat}: must be at least 1")
    overrides = [
        f"online.episodes={args.episodes}",
        "online.seeds=[0]",
        "pretrain.episodes=2",
        "pretrain.bc_batches=5",
        *args.set,
    ]
    cfg = load_config(args.config, overrides)
    n = cfg.ppo.n_steps
    load0 = os.getloadavg()
    print(f"machine load (1, 5, 15 min) before: {load0} on {os.cpu_count()} cores")
    print(f"K = {args.episodes} episodes of {cfg.time.steps} steps, Table-2 PPO (n_steps {n})")
    ratios, floors, fives = [], [], []
    with torch_threads(1):
        rto = stages.run_rto(cfg).tables
        ltv = stages.run_ltv(cfg, rto).tables
        for pair in range(args.repeat):
            order = ("floor", "stage5") if pair % 2 == 0 else ("stage5", "floor")
            runs: dict[str, Timing] = {}
            for which in order:
                if which == "floor":
                    runs["floor"] = floor_run(cfg, args.episodes)
                else:
                    runs["stage5"], total = stage5_run(cfg, args.episodes, rto, ltv)
            floor, stage5 = runs["floor"], runs["stage5"]
            f, s5 = floor.long_run_per_step(n), stage5.long_run_per_step(n)
            update = statistics.median(stage5.updates) / statistics.median(floor.updates)
            print(f"pair {pair + 1} ({' first, '.join(order)} second):")
            _print_run("trivial env + PPO", floor)
            _print_run("stage 5 training", stage5)
            print(
                "  stage 5 with its evaluation, per step as run:"
                f" {total / stage5.steps * 1e3:.3f} ms"
            )
            print(
                f"  per step, one update every {n} steps: floor {f * 1e3:.3f},"
                f" stage 5 {s5 * 1e3:.3f} ms"
            )
            print(f"  ratio stage 5 / floor: {s5 / f:.2f}x")
            print(
                f"    rollouts alone {stage5.rollout_per_step() / floor.rollout_per_step():.2f}x,"
                f" an update alone {update:.2f}x,"
                f" as run {stage5.per_step() / floor.per_step():.2f}x"
            )
            ratios.append(s5 / f)
            floors.append(f)
            fives.append(s5)
        env_alone = env_alone_per_step(cfg, args.episodes, rto, ltv)
        clip = global_clip_per_minibatch(cfg)
    print(f"stage 5's environment alone, per step: {env_alone * 1e3:.3f} ms (no PPO between)")
    if args.repeat > 1:
        print(
            f"pairs' ratios {', '.join(f'{r:.2f}' for r in ratios)}x: median"
            f" {statistics.median(ratios):.2f}x; ratio of the medians"
            f" {statistics.median(fives) / statistics.median(floors):.2f}x"
            f" ({statistics.median(fives) * 1e3:.3f} / {statistics.median(floors) * 1e3:.3f} ms)"
        )
    print(f"ratio stage 5 / floor                    : {statistics.median(ratios):8.2f}x")
    per_update = clip * cfg.ppo.n_epochs * (n // cfg.ppo.batch_size)
    print(
        f"SB3's global clip at inf (skipped in stage 5's update): {clip * 1e6:.1f} us per"
        f" minibatch, {per_update * 1e3:.1f} ms per update"
    )
    print(f"machine load (1, 5, 15 min) after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
