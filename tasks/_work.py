"""Work models of the RL stages: how many plant steps a config asks for.

A stage's time estimate is its work (here, simulated plant steps, each with a policy
decision and its share of the PPO updates) times a cost per step measured on this
machine (:func:`tasks._stage.estimate_seconds`).
"""

from __future__ import annotations

import os

from ilcirl_core.config import ConfigError, ExperimentConfig

#: environment variable: processes a pipeline run computes in (stages side by side, seeds)
WORKERS_ENV = "ILCIRL_WORKERS"


def pipeline_workers() -> int:
    """Processes a pipeline run computes in: ``ILCIRL_WORKERS``, default the cores this
    process may use. Independent stages run side by side in that many processes, and the
    seeds of stages 5 and 6 are spread over them. The results do not depend on it, so it
    is not part of any stage key.

    Raises
    ------
    ConfigError
        If ``ILCIRL_WORKERS`` is not a positive integer.
    """
    raw = os.environ.get(WORKERS_ENV, "").strip() or str(len(os.sched_getaffinity(0)))
    if not raw.isdigit() or int(raw) < 1:
        raise ConfigError(f"{WORKERS_ENV}={raw!r}: must be a positive integer (processes)")
    return int(raw)


def seed_workers(cfg: ExperimentConfig) -> int:
    """Processes for the seeds of stages 5 and 6: :func:`pipeline_workers`, at most one per
    seed (1 inside a stage process, where the other processes are busy with other stages).

    Raises
    ------
    ConfigError
        If ``ILCIRL_WORKERS`` is not a positive integer.
    """
    return min(pipeline_workers(), len(cfg.online.seeds))


def evaluation_points(cfg: ExperimentConfig) -> int:
    """How often the agent is evaluated: before training, every ``eval_every``, at the end."""
    K, every = cfg.online.episodes, cfg.online.eval_every
    return len({0, K, *range(every, K + 1, every)})


def online_steps(cfg: ExperimentConfig) -> float:
    """Stage 5: K training episodes, the evaluations (3 modes) and the evaluation on the
    training stream's continuation (up to 3 controllers) for every seed."""
    o = cfg.online
    per_seed = o.episodes + (evaluation_points(cfg) * o.eval_episodes + o.continuation_episodes) * 3
    return float(len(cfg.online.seeds) * per_seed * cfg.time.steps)


def baseline_steps(cfg: ExperimentConfig) -> float:
    """Stage 6: plain PPO and the informer alone (K episodes each), evaluations in 2 modes."""
    per_seed = 2 * cfg.online.episodes + evaluation_points(cfg) * cfg.online.eval_episodes * 2
    return float(len(cfg.online.seeds) * per_seed * cfg.time.steps)


def pretrain_steps(cfg: ExperimentConfig) -> float:
    """Stage 4: Algorithm 1's episodes, the informer batches for BC, the held-out batches."""
    p = cfg.pretrain
    return float((p.episodes + p.bc_batches + 2 * p.eval_episodes) * cfg.time.steps)
