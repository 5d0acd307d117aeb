"""The imitation and replay terms of the PPO update of :class:`ilcirl_core.rl.ppo.IlcirlPPO`.

:func:`imitation_loss` is the Gaussian negative log-likelihood of the informer's proposal at
the agent's states (the policy's spread detached), :func:`replay_loss` the same term on a
minibatch of the pretraining pairs, and :func:`train_with_imitation` SB3's PPO update with
both terms added to the loss of every minibatch.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import torch as th
from stable_baselines3.common.distributions import DiagGaussianDistribution
from stable_baselines3.common.policies import ActorCriticPolicy, BaseModel
from stable_baselines3.common.utils import explained_variance

if TYPE_CHECKING:
    from ilcirl_core.rl.ppo import IlcirlPPO


def policy_mean(policy: ActorCriticPolicy, obs: th.Tensor) -> th.Tensor:
    """The Gaussian policy's mean (raw action units, unclipped) at ``obs``.

    The mean path of ``policy.get_distribution(obs)`` (features, actor network, action
    layer) without building the distribution, whose spread and argument checks cost more
    than the small network here; the values and gradients are the same.
    """
    if not isinstance(policy.action_dist, DiagGaussianDistribution):
        raise TypeError(f"a Gaussian policy is needed, got {type(policy.action_dist).__name__}")
    features = BaseModel.extract_features(policy, obs, policy.pi_features_extractor)  # as SB3
    return policy.action_net(policy.mlp_extractor.forward_actor(features))


def imitation_loss(policy: ActorCriticPolicy, obs: th.Tensor, targets: th.Tensor) -> th.Tensor:
    """``½ mean(((μ(s) − target)/σ)²)`` over the known targets, σ detached.

    Parameters
    ----------
    policy
        The Gaussian policy (its mean ``μ`` and log-std ``log σ``).
    obs, targets
        States and the informer's raw proposals at them (NaN where unknown).
    """
    mean = policy_mean(policy, obs)
    sigma = th.exp(policy.log_std).detach()
    known = th.isfinite(targets)
    z = th.where(known, (mean - targets) / sigma, th.zeros_like(mean))
    return 0.5 * (z**2).sum() / known.sum().clamp(min=1)


def replay_loss(model: IlcirlPPO, n: int) -> th.Tensor:
    """The imitation term on ``n`` pretraining pairs drawn from the replay.

    Parameters
    ----------
    model
        The agent, with its replay pairs and their generator (``IlcirlPPO.hand_over``).
    n
        Pairs drawn (with replacement).
    """
    if model.replay_obs is None or model.replay_targets is None or model.replay_weight <= 0:
        return th.zeros(())
    idx = th.randint(0, model.replay_obs.shape[0], (n,), generator=model._replay_gen)
    return imitation_loss(model.policy, model.replay_obs[idx], model.replay_targets[idx])


def train_with_imitation(model: IlcirlPPO, weight: float) -> None:  # SB3's PPO.train, kept whole
    """SB3 2.9's ``PPO.train`` (Box actions, no value clipping) plus the imitation term.

    The structure, the losses, the early stop on ``target_kl`` and the logged values
    are SB3's; sharing the minibatch and the optimizer step with the PPO terms is the
    point of putting the imitation term here rather than in separate steps.

    Parameters
    ----------
    model
        The agent, updated in place from its rollout buffer.
    weight
        ``w·c(k)``, the imitation term's weight (``IlcirlPPO.imitation_factor``).
    """
    model.policy.set_training_mode(True)
    model._update_learning_rate(model.policy.optimizer)
    clip_range = model.clip_range(model._current_progress_remaining)  # type: ignore[operator]
    logs: dict[str, list[float]] = {
        k: [] for k in ("pg", "value", "entropy", "clip", "kl", "imitation", "replay")
    }
    loss = th.zeros(())
    for _ in range(model.n_epochs):
        stop = False
        for data in model.rollout_buffer.get(model.batch_size):
            values, log_prob, entropy = model.policy.evaluate_actions(
                data.observations, data.actions
            )
            adv = data.advantages
            if model.normalize_advantage and len(adv) > 1:
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            ratio = th.exp(log_prob - data.old_log_prob)
            pg = -th.min(adv * ratio, adv * th.clamp(ratio, 1 - clip_range, 1 + clip_range))
            policy_loss = pg.mean()
            value_loss = th.nn.functional.mse_loss(data.returns, values.flatten())
            entropy_loss = -th.mean(-log_prob) if entropy is None else -th.mean(entropy)
            imitation = (
                imitation_loss(model.policy, data.observations, data.targets)  # type: ignore[attr-defined]
                if weight > 0
                else th.zeros(())
            )
            replay = replay_loss(model, len(adv))
            loss = (
                policy_loss
                + model.ent_coef * entropy_loss
                + model.vf_coef * value_loss
                + weight * imitation
                + model.replay_weight * replay
            )
            with th.no_grad():
                log_ratio = log_prob - data.old_log_prob
                kl = float(th.mean((th.exp(log_ratio) - 1) - log_ratio))
            for key, val in (
                ("pg", policy_loss.item()),
                ("value", value_loss.item()),
                ("entropy", entropy_loss.item()),
                ("clip", float(th.mean((th.abs(ratio - 1) > clip_range).float()))),
                ("kl", kl),
                ("imitation", imitation.item()),
                ("replay", replay.item()),
            ):
                logs[key].append(val)
            if model.target_kl is not None and kl > 1.5 * model.target_kl:
                stop = True
                break
            model.policy.optimizer.zero_grad()
            loss.backward()
            if math.isfinite(model.max_grad_norm):  # SB3's global clip; IlcirlPPO sets inf,
                # where it would scale every gradient by exactly 1 (GroupClippedAdam clips)
                th.nn.utils.clip_grad_norm_(model.policy.parameters(), model.max_grad_norm)
            model.policy.optimizer.step()
        model._n_updates += 1
        if stop:
            break
    buf = model.rollout_buffer
    mean = {k: float(np.mean(v)) if v else float("nan") for k, v in logs.items()}
    for key, name in (
        ("entropy", "entropy_loss"),
        ("pg", "policy_gradient_loss"),
        ("value", "value_loss"),
        ("kl", "approx_kl"),
        ("clip", "clip_fraction"),
        ("imitation", "imitation_loss"),
        ("replay", "replay_loss"),
    ):
        model.logger.record(f"train/{name}", mean[key])
    model.logger.record("train/loss", loss.item())
    model.logger.record(
        "train/explained_variance",
        explained_variance(buf.values.flatten(), buf.returns.flatten()),
    )
    model.logger.record("train/std", th.exp(model.policy.log_std).mean().item())
    model.logger.record("train/imitation_weight", weight)
    model.logger.record("train/n_updates", model._n_updates, exclude="tensorboard")
    model.logger.record("train/clip_range", clip_range)
