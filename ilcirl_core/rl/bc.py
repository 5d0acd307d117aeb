"""Behaviour cloning of the informer: the policy mean regressed on ``(x̂, u_ILC)`` pairs.

SB3 has no pretraining (and the ``imitation`` package pins an older SB3 and gymnasium),
so the policy mean is fitted directly: mean-squared error of
the policy mean (:func:`ilcirl_core.rl.imitation.policy_mean`) against the raw targets
``raw_from_input(u_ILC)``. Only the mean path is trained; the log-std is left as it is
(BC does not fit the spread).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import PPO

from ilcirl_core.config import ExperimentConfig, PretrainConfig
from ilcirl_core.ltv import LTVModel
from ilcirl_core.plant import BatchPlant
from ilcirl_core.rl import envs
from ilcirl_core.rl.imitation import policy_mean
from ilcirl_core.rl.ppo import set_log_std
from ilcirl_core.rl.spaces import raw_from_input


@dataclass
class BCResult:
    """Outcome of :func:`behaviour_clone`.

    Attributes
    ----------
    loss
        Mean-squared error of the raw mean per epoch.
    elapsed_s
        Wall time at the end of each epoch, s.
    samples
        Number of ``(obs, u_ILC)`` pairs.
    """

    loss: list[float] = field(default_factory=list)
    elapsed_s: list[float] = field(default_factory=list)
    samples: int = 0


def behaviour_clone(  # long: its numpydoc docstring
    model: PPO,
    obs: np.ndarray,
    u_ilc: np.ndarray,
    pcfg: PretrainConfig,
    *,
    batch_size: int,
    seed: int,
    u_lb: Any,
    u_ub: Any,
    log_std: float | None = None,
    foreach: bool = True,
) -> BCResult:
    """Fit the policy mean to the informer's inputs by mean-squared error.

    Regresses the policy mean on ``raw_from_input(u_ILC)`` with Adam (``pcfg.bc_lr``) for
    ``pcfg.bc_epochs`` epochs of shuffled minibatches (shuffles from ``seed``). If
    ``log_std`` is given the log-std is then set to it.

    Parameters
    ----------
    model
        The agent whose mean path is trained in place.
    obs, u_ilc
        Observations ``(n, d)`` and the informer's inputs ``(n, n_u)``.
    pcfg
        ``bc_lr`` and ``bc_epochs``.
    batch_size, seed
        Minibatch size and shuffling seed.
    u_lb, u_ub
        Input bounds of the raw scaling.
    log_std
        Log-std to set afterwards (None: leave it).
    foreach
        Adam's step in torch's ``foreach`` form (one call per operation over all tensors)
        or, False, in the per-tensor loop torch picks on a CPU: the same numbers, bit for
        bit, the first in fewer Python calls (``benchmarks/bench_update.py`` times both).
    """
    policy = model.policy
    X = th.as_tensor(np.asarray(obs, np.float32))
    raw = raw_from_input(np.asarray(u_ilc, float).reshape(len(X), -1), u_lb, u_ub)
    Y = th.as_tensor(raw.astype(np.float32))
    params = [*policy.mlp_extractor.policy_net.parameters(), *policy.action_net.parameters()]
    opt = th.optim.Adam(params, lr=pcfg.bc_lr, foreach=foreach)
    gen = th.Generator().manual_seed(int(seed))
    n = X.shape[0]
    res = BCResult(samples=int(n))
    t0 = time.perf_counter()
    policy.set_training_mode(True)
    for _ in range(pcfg.bc_epochs):
        perm = th.randperm(n, generator=gen)
        total = 0.0
        for start in range(0, n, batch_size):
            idx = perm[start : start + batch_size]
            mean = policy_mean(policy, X[idx])
            loss = th.nn.functional.mse_loss(mean, Y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        res.loss.append(total / n)
        res.elapsed_s.append(time.perf_counter() - t0)
    policy.set_training_mode(False)
    if log_std is not None:
        set_log_std(model, log_std)
    return res


def collect_informer_pairs(
    cfg: ExperimentConfig, plant: BatchPlant, model: LTVModel, batches: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """``(obs, u_ILC)`` pairs of ``batches`` informer-driven pretraining episodes.

    The informer is the agent's teacher (``ilc.teacher_tracking_weight``). Returns
    observations ``(n, d)`` (float32) and the informer's inputs ``(n, n_u)``.
    """
    env = envs.PretrainEnv(cfg, model, plant, seed=seed, teacher=True)
    X: list[np.ndarray] = []
    U: list[np.ndarray] = []
    obs, info = env.reset(seed=seed)
    for _ in range(batches):
        done = False
        while not done:
            X.append(obs)
            U.append(np.asarray(info["u_ilc_next"], float))
            obs, _, _, done, info = env.step(env.informer_raw_action())
        obs, info = env.reset()
    return np.asarray(X, np.float32), np.asarray(U, float).reshape(len(U), -1)
