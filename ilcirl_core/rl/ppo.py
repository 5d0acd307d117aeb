"""PPO per Table 2: separate 2×100 tanh actor and critic, two learning rates, CPU, seeded.

SB3 has one optimizer per policy. :class:`TwoGroupPolicy` builds one Adam with two
parameter groups, actor (``policy_net``, ``action_net``, ``log_std``) at the actor learning
rate and critic (``value_net`` of the extractor and the value head) at the critic learning
rate (Table 2), and clips the gradient norm *per group* so that large value-loss gradients
never shrink the actor's step. :class:`IlcirlPPO` keeps those group rates (SB3's
``_update_learning_rate`` would otherwise overwrite both), and can add an imitation term on
the informer's proposal to the actor's loss (``online.imitation_weight``; 0: SB3's PPO as it
is): the term and the update with it are in :mod:`ilcirl_core.rl.imitation`. Saving and
loading an agent: :mod:`ilcirl_core.rl.agent_io`; torch threads: :mod:`ilcirl_core.rl.threads`.

The classes a saved agent names by their import path (:class:`TwoGroupPolicy`,
:class:`ImitationRolloutBuffer`) stay here, so that the agents' bytes do not change.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import HumanOutputFormat, Logger
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.type_aliases import MaybeCallback, Schedule

from ilcirl_core.config import ExperimentConfig
from ilcirl_core.rl.imitation import train_with_imitation

#: ``obs -> raw action`` (shape ``(n_u,)``): what the environments and controllers call
Policy = Callable[[np.ndarray], np.ndarray]


def as_policy(agent: BaseAlgorithm | Callable[[np.ndarray], Any]) -> Policy:
    """``obs -> raw action`` of an SB3 model (deterministic) or of a plain callable."""
    if isinstance(agent, BaseAlgorithm):

        def sb3(obs: np.ndarray) -> np.ndarray:
            act, _ = agent.predict(np.asarray(obs, np.float32), deterministic=True)
            return np.asarray(act, np.float32).reshape(-1)

        return sb3

    def plain(obs: np.ndarray) -> np.ndarray:
        return np.asarray(agent(obs), np.float32).reshape(-1)

    return plain


class GroupClippedAdam(th.optim.Adam):
    """Adam that clips the gradient norm of each parameter group to its ``max_grad_norm``.

    Each step runs in torch's ``foreach`` form (one call per operation over all of a group's
    tensors) instead of the per-tensor loop torch picks on a CPU: the same operations on the
    same numbers, bit for bit (a test compares the two), in far fewer Python calls: a few
    percent of a PPO update (``benchmarks/bench_update.py`` times both). The groups keep the
    ``foreach`` value they were given, so a saved agent's optimizer state is what it was.
    """

    #: step in torch's ``foreach`` form (False: its per-tensor loop, the benchmark's alternative)
    foreach: bool = True

    def step(self, closure: Callable[[], float] | None = None) -> Any:
        """Clip per group, then take the Adam step (``foreach`` form)."""
        for group in self.param_groups:
            limit = group.get("max_grad_norm")
            if limit is not None and np.isfinite(limit):
                th.nn.utils.clip_grad_norm_(group["params"], limit)
        given = [group["foreach"] for group in self.param_groups]
        for group in self.param_groups:
            group["foreach"] = self.foreach
        try:
            return super().step(closure)
        finally:
            for group, value in zip(self.param_groups, given, strict=True):
                group["foreach"] = value


class TwoGroupPolicy(ActorCriticPolicy):
    """Actor-critic policy with one optimizer of two parameter groups (Table 2).

    Parameters
    ----------
    actor_lr, critic_lr
        Learning rates of the actor group (``mlp_extractor.policy_net``, ``action_net``,
        ``log_std``) and the critic group (``mlp_extractor.value_net``, ``value_net``).
    group_max_grad_norm
        Gradient-norm limit applied to each group separately.
    *args, **kwargs
        As for :class:`~stable_baselines3.common.policies.ActorCriticPolicy`.
    """

    def __init__(
        self,
        *args: Any,
        actor_lr: float = 5e-5,
        critic_lr: float = 1e-4,
        group_max_grad_norm: float = 0.5,
        **kwargs: Any,
    ) -> None:
        self.actor_lr = actor_lr
        self.critic_lr = critic_lr
        self.group_max_grad_norm = group_max_grad_norm
        super().__init__(*args, **kwargs)

    def set_training_mode(self, mode: bool) -> None:
        """SB3's switch of every module to ``mode``, skipped when the policy is in it already.

        ``predict`` switches on every call, and the walk over the policy's 16 modules was a
        fifth of a deterministic action (``benchmarks/bench_lean_controller.py`` times both).
        The modes change no number here (no
        dropout, no normalization layers); every switch the stages make goes through this
        method, which keeps the modules' modes equal to the policy's.
        """
        if self.training != mode:
            super().set_training_mode(mode)

    def actor_parameters(self) -> list[th.nn.Parameter]:
        """Parameters of the mean path and the log-std."""
        return [
            *self.mlp_extractor.policy_net.parameters(),
            *self.action_net.parameters(),
            self.log_std,
        ]

    def critic_parameters(self) -> list[th.nn.Parameter]:
        """Parameters of the value path."""
        return [*self.mlp_extractor.value_net.parameters(), *self.value_net.parameters()]

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        actor, critic = self.actor_parameters(), self.critic_parameters()
        ids = {id(p) for p in actor} | {id(p) for p in critic}
        missing = [n for n, p in self.named_parameters() if id(p) not in ids]
        if missing:
            raise RuntimeError(f"parameters in neither group: {missing}")
        kw = {k: v for k, v in self.optimizer_kwargs.items() if k != "lr"}
        groups = [("actor", actor, self.actor_lr), ("critic", critic, self.critic_lr)]
        self.optimizer = GroupClippedAdam(
            [
                {
                    "params": params,
                    "lr": lr,
                    "base_lr": lr,
                    "name": name,
                    "max_grad_norm": self.group_max_grad_norm,
                }
                for name, params, lr in groups
            ],
            **kw,
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            actor_lr=self.actor_lr,
            critic_lr=self.critic_lr,
            group_max_grad_norm=self.group_max_grad_norm,
        )
        return data


class ImitationSamples(NamedTuple):
    """SB3's rollout samples plus the informer's raw proposal ``raw(u_ILC)`` per step."""

    observations: th.Tensor
    actions: th.Tensor
    old_values: th.Tensor
    old_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    targets: th.Tensor


class ImitationRolloutBuffer(RolloutBuffer):
    """A rollout buffer that also keeps ``raw(u_ILC)`` of every step (NaN where unknown)."""

    def reset(self) -> None:
        """Empty the buffer; the targets start unknown."""
        self.targets = np.full(
            (self.buffer_size, self.n_envs, self.action_dim), np.nan, dtype=np.float32
        )
        super().reset()

    def get(self, batch_size: int | None = None) -> Any:
        """Minibatches of :class:`ImitationSamples` (the targets flattened like the rest)."""
        if not self.generator_ready:
            self.targets = self.swap_and_flatten(self.targets)
        yield from super().get(batch_size)

    def _get_samples(  # type: ignore[override]
        self, batch_inds: np.ndarray, env: Any = None
    ) -> ImitationSamples:
        # (the override returns SB3's samples with one field more)
        base = super()._get_samples(batch_inds, env)
        return ImitationSamples(*base, self.to_torch(self.targets[batch_inds]))


class ImitationTargets(BaseCallback):
    """Write each step's ``info["u_ilc_raw"]`` into the rollout buffer slot of that step.

    In SB3's ``collect_rollouts`` the callback's ``on_step`` runs after ``env.step`` and
    before ``rollout_buffer.add``, so ``buffer.pos`` is the slot of the observation that
    produced this step's action.
    """

    def _on_step(self) -> bool:
        buf = getattr(self.model, "rollout_buffer", None)
        if isinstance(buf, ImitationRolloutBuffer) and buf.pos < buf.buffer_size:
            for i, info in enumerate(self.locals["infos"]):
                if "u_ilc_raw" in info:
                    buf.targets[buf.pos, i] = info["u_ilc_raw"]
        return True


class IlcirlPPO(PPO):
    """PPO whose optimizer keeps a learning rate per parameter group, with an optional
    imitation term on the informer's proposal in the actor's loss.

    SB3 writes one schedule value into every group at each update; here each group keeps
    its ``base_lr`` (constant rates, as in Table 2). The global gradient clipping of SB3 is
    disabled (``max_grad_norm = inf``) because :class:`GroupClippedAdam` clips per group.

    With ``imitation_weight = w > 0`` the loss of every minibatch gets
    ``w·c(k)·½·mean(((μ(s) − raw(u_ILC))/σ)²)``: the Gaussian negative log-likelihood of the
    informer's proposal at the agent's own rollout states, with the policy's spread ``σ``
    detached (so the weight means the same at every log-std, and the spread is left to PPO
    and its entropy term); ``c(k) = 1`` (``constant``) or the hand-over schedule
    ``(K − k)/K`` of Eq. 44 (``handover``). The proposals come from the environment's
    ``info["u_ilc_raw"]`` (:class:`ImitationTargets`, :class:`ImitationRolloutBuffer`).

    Three options of the online hand-over (all off by default), set with :meth:`hand_over`:
    the same term on a minibatch of the pretraining pairs in every update (replay: the
    regime before the disturbance drifted is not forgotten), a log-std frozen on a linear
    schedule over the episodes, and the actor's learning rate annealed linearly over them.
    """

    #: attributes never saved with the agent (the replay pairs; its generator)
    _NOT_SAVED = ("replay_obs", "replay_targets", "_replay_gen")

    def __init__(
        self,
        *args: Any,
        imitation_weight: float = 0.0,
        imitation_schedule: str = "constant",
        **kwargs: Any,
    ) -> None:
        self.imitation_weight = float(imitation_weight)
        self.imitation_schedule = imitation_schedule
        self.replay_weight = 0.0
        self.replay_obs: th.Tensor | None = None
        self.replay_targets: th.Tensor | None = None
        self._replay_gen: th.Generator | None = None
        self.log_std_schedule: tuple[float, float] | None = None
        self.actor_lr_final: float | None = None
        if self.imitation_weight > 0:
            kwargs["rollout_buffer_class"] = ImitationRolloutBuffer
        super().__init__(*args, **kwargs)

    def hand_over(
        self,
        *,
        replay: tuple[np.ndarray, np.ndarray, float] | None = None,
        log_std: tuple[float, float] | None = None,
        actor_lr_final: float | None = None,
        seed: int = 0,
    ) -> None:
        """Switch on the hand-over options.

        Parameters
        ----------
        replay
            ``(observations, raw targets, weight)`` of the pretraining pairs.
        log_std
            ``(start, end)`` of the frozen log-std's linear schedule over ``k = 0..K``.
        actor_lr_final
            The actor's learning rate at ``k = K`` as a fraction of its base rate.
        seed
            Seed of the replay minibatches.
        """
        if replay is not None:
            obs, targets, weight = replay
            self.replay_obs = th.as_tensor(np.array(obs, np.float32))
            self.replay_targets = th.as_tensor(np.array(targets, np.float32))
            self.replay_weight = float(weight)
            self._replay_gen = th.Generator().manual_seed(int(seed))
        if log_std is not None:
            self.log_std_schedule = (float(log_std[0]), float(log_std[1]))
            self.policy.log_std.requires_grad_(False)
            set_log_std(self, self.log_std_schedule[0])
        self.actor_lr_final = actor_lr_final

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), *self._NOT_SAVED]

    def progress_k(self) -> float:
        """``k/K`` of the training environment (its episode counter), in ``[0, 1]``."""
        if self.env is None:
            return 0.0
        k, K = (int(v[0]) for v in (self.env.get_attr("episode"), self.env.get_attr("K")))
        return min(1.0, max(0.0, k / K))

    def _update_learning_rate(
        self, optimizers: list[th.optim.Optimizer] | th.optim.Optimizer
    ) -> None:
        opts = optimizers if isinstance(optimizers, list) else [optimizers]
        for opt in opts:
            for group in opt.param_groups:
                group["lr"] = group.get("base_lr", group["lr"])
                if group.get("name") == "actor" and self.actor_lr_final is not None:
                    group["lr"] *= 1.0 - (1.0 - self.actor_lr_final) * self.progress_k()
                self.logger.record(f"train/learning_rate_{group.get('name', 'group')}", group["lr"])

    def learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "PPO",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> IlcirlPPO:
        """SB3's ``learn``, with the imitation targets recorded when the term is on, and
        :func:`quiet_logger` unless a logger was set (SB3's own makes an empty folder
        ``SB3-<date>`` in the temporary directory at every call)."""
        if not self._custom_logger:
            self.set_logger(quiet_logger(self.verbose))
        if self.imitation_weight > 0:
            if callback is None:
                callback = ImitationTargets()
            elif isinstance(callback, BaseCallback):
                callback = CallbackList([ImitationTargets(), callback])
            else:
                raise TypeError("with the imitation term, pass one BaseCallback or none")
        super().learn(
            total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar
        )
        return self

    def imitation_factor(self) -> float:
        """``w·c(k)``: the imitation term's weight at the current episode."""
        if self.imitation_schedule == "constant":
            return self.imitation_weight
        return self.imitation_weight * (1.0 - self.progress_k())

    def train(self) -> None:
        """SB3's PPO update; with the imitation term, the same update plus that term. A
        scheduled log-std is set for the next rollout after the update (so a rollout and
        its update share σ)."""
        if self.imitation_weight <= 0 and self.replay_weight <= 0:
            super().train()
        else:
            train_with_imitation(self, self.imitation_factor())
        if self.log_std_schedule is not None:
            a, b = self.log_std_schedule
            set_log_std(self, a + (b - a) * self.progress_k())


def quiet_logger(verbose: int) -> Logger:
    """An SB3 logger that writes no files: SB3's table on standard output with
    ``verbose >= 1``, nothing otherwise (values are still recorded)."""
    return Logger(folder=None, output_formats=[HumanOutputFormat(sys.stdout)] if verbose else [])


def make_ppo(
    cfg: ExperimentConfig,
    env: gym.Env | Any,
    seed: int,
    *,
    log_std_init: float = 0.0,
    imitation_weight: float = 0.0,
    imitation_schedule: str = "constant",
    verbose: int = 0,
) -> IlcirlPPO:
    """Build the Table-2 PPO agent: separate 2×hidden tanh actor and critic, CPU, seeded.

    Parameters
    ----------
    cfg
        Reads ``cfg.ppo``.
    env
        A gymnasium env (or VecEnv) with the raw action space of
        :func:`ilcirl_core.rl.spaces.raw_action_space`.
    seed
        Seeds SB3 (network init, action sampling) and the env's first reset.
    log_std_init
        Initial log-std of the Gaussian policy (raw units).
    imitation_weight, imitation_schedule
        The imitation term on the informer's proposal (:class:`IlcirlPPO`; 0: none).
    verbose
        SB3 verbosity (0: silent, as the core never prints).
    """
    p = cfg.ppo
    h = p.hidden
    policy_kwargs = dict(
        net_arch=dict(pi=[h, h], vf=[h, h]),  # Section 4.1.3: 2 x 100 tanh each
        activation_fn=th.nn.Tanh,
        log_std_init=log_std_init,
        actor_lr=p.actor_lr,
        critic_lr=p.critic_lr,
        group_max_grad_norm=p.max_grad_norm,
    )
    return IlcirlPPO(
        TwoGroupPolicy,
        env,
        learning_rate=p.critic_lr,  # unused by the two groups; logged by SB3
        n_steps=p.n_steps,
        batch_size=p.batch_size,
        n_epochs=p.n_epochs,
        gamma=p.gamma,
        ent_coef=p.ent_coef,
        clip_range=p.clip_range,
        max_grad_norm=float("inf"),
        policy_kwargs=policy_kwargs,
        seed=seed,
        device="cpu",
        verbose=verbose,
        target_kl=p.target_kl,
        imitation_weight=imitation_weight,
        imitation_schedule=imitation_schedule,
    )


def set_log_std(model: PPO, value: float) -> None:
    """Set the policy's log-std (raw action units) in place."""
    with th.no_grad():
        model.policy.log_std.fill_(value)
