"""The sections of the reinforcement-learning stages: PPO (Table 2), pretraining (stage 4,
Algorithm 1, behaviour cloning), online training (stages 5 and 6, Algorithm 2) and the
exploration study."""

from __future__ import annotations

from typing import Annotated, Literal, TypeVar

from pydantic import AfterValidator, Field, model_validator

from ilcirl_core.config.sections import _Frozen, repeated

_V = TypeVar("_V", int, float)


def _distinct(values: tuple[_V, ...]) -> tuple[_V, ...]:
    """Reject a value given twice: the stages group their rows by it, so a repeat would
    merge two copies of one run into one group."""
    twice = repeated(values)
    if twice:
        raise ValueError(f"{twice} given more than once; give each value once")
    return values


class PPOConfig(_Frozen):
    """Table 2: PPO hyperparameters shared by IL-CIRL and the baseline."""

    critic_lr: float = Field(1e-4, gt=0, lt=1)
    actor_lr: float = Field(5e-5, gt=0, lt=1)
    n_epochs: int = Field(10, ge=1, le=1000)
    gamma: float = Field(0.99, gt=0, le=1)
    ent_coef: float = Field(0.02, ge=0)
    batch_size: int = Field(64, ge=2, le=1_000_000)
    n_steps: int = Field(2048, ge=8, le=1_000_000, description="experience horizon")
    clip_range: float = Field(0.2, gt=0, lt=1)
    hidden: int = Field(100, ge=1, le=4096, description="units per hidden layer (2 layers)")
    observe_time: bool = Field(False, description="append normalized time to observations")
    observation: tuple[Literal["tracked_ahead_free", "product_free"], ...] = Field(
        ("tracked_ahead_free", "product_free"),
        description=(
            "filter features appended to the filtered state (empty: the paper's state-only "
            "observation): the filter's free prediction of the tracked state over the next "
            "steps and of the final product (docs/handover.md)"
        ),
    )
    observation_horizon: int = Field(
        3, ge=1, le=100, description="steps ahead of the tracked-state feature"
    )
    max_grad_norm: float = Field(
        0.5, gt=0, description="gradient-norm limit, applied to actor and critic groups separately"
    )
    target_kl: float | None = Field(
        None, gt=0, description="SB3's early stop of an update on the approximate KL (None: off)"
    )

    @model_validator(mode="after")
    def _batch_within_rollout(self) -> PPOConfig:
        if self.batch_size > self.n_steps:  # SB3 would cut every mini-batch to n_steps
            raise ValueError(
                f"batch_size={self.batch_size} must not exceed n_steps={self.n_steps}, the "
                "experience of one update"
            )
        return self


class PretrainConfig(_Frozen):
    """Stage 4 (Algorithm 1) and behaviour cloning."""

    method: Literal["bc", "ppo"] = Field("bc", description="which pretraining feeds stage 5")
    episodes: int = Field(200, ge=1, le=100_000, description="Algorithm-1 episodes")
    reward: Literal["abs", "squared"] = Field("abs", description="Eq. 58 or Algorithm 1 line 10")
    bc_batches: int = Field(1000, ge=1, le=100_000, description="informer batches collected for BC")
    bc_epochs: int = Field(60, ge=1, le=100_000, description="epochs of behaviour cloning")
    bc_lr: float = Field(1e-3, gt=0, lt=1)
    eval_episodes: int = Field(
        3,
        ge=1,
        le=1000,
        description="held-out informer batches for the imitation error of each agent",
    )


class OnlineConfig(_Frozen):
    """Stage 5 (Algorithm 2) and stage 6: online training, same K for the baseline.

    ``log_std_init`` (raw action units) is the Gaussian policy's log-std when online
    training starts; behaviour cloning fits the mean only, so it is a free choice, made by
    the exploration study (``docs/handover.md``).
    """

    episodes: int = Field(1000, ge=1, le=100_000, description="K, total online episodes")
    alpha: float = Field(10.0, ge=0, description="weight of the imitation penalty")
    beta: float = Field(0.1, ge=0, description="weight of the discrete reward r_d")
    theta_gain: float = Field(1.1, gt=0, description="1.1 in Eq. 44")
    log_std_init: float = Field(
        -4.0,
        le=2,
        description="policy log-std at online start (raw units; see the class docstring)",
    )
    imitation_weight: float = Field(
        3.0,
        ge=0,
        le=1000,
        description=(
            "weight of the imitation term on the informer's proposal u_ILC in the actor's loss "
            "(0: the paper's Algorithm 2, PPO as it is; docs/handover.md)"
        ),
    )
    imitation_schedule: Literal["constant", "handover"] = Field(
        "constant",
        description="the imitation weight constant, or decaying with Eq. 44's (K - k)/K",
    )
    replay_weight: float = Field(
        3.0,
        ge=0,
        le=1000,
        description=(
            "weight of the same imitation term on a minibatch of the pretraining pairs in "
            "every update (0: none); keeps what the regime before the drift needed"
        ),
    )
    log_std_final: float | None = Field(
        -5.0,
        le=2,
        description=(
            "the policy's log-std frozen and moved linearly from log_std_init to this over "
            "the K episodes (None: learned by PPO, as in the paper)"
        ),
    )
    actor_lr_final: float | None = Field(
        0.1,
        gt=0,
        le=1,
        description=(
            "the actor's learning rate at k = K as a fraction of ppo.actor_lr, annealed "
            "linearly (None: constant, Table 2)"
        ),
    )
    baseline_tracking_weight: float = Field(
        1.0, ge=0, description="weight of -(T - T_ref)^2 in the PPO baseline reward"
    )
    seeds: Annotated[
        tuple[Annotated[int, Field(ge=0, lt=2**31)], ...], AfterValidator(_distinct)
    ] = Field((0,), min_length=1, max_length=100, description="seeds of stages 5-6 (distinct)")
    reward_signal: Literal["estimate", "measured", "true"] = Field(
        "estimate",
        description="T in Table 3: Kalman estimate (Eq. 45's x_hat), noisy measurement or true",
    )
    eval_every: int = Field(
        100,
        ge=1,
        description=(
            "deterministic evaluation every this many training episodes (also before the "
            "first and after the last)"
        ),
    )
    eval_episodes: int = Field(
        5, ge=1, le=1000, description="held-out batches per evaluation and mode"
    )
    shield: bool = Field(
        True,
        description=(
            "the fusion's safety shield: an applied input whose predicted effect breaks a "
            "path constraint the informer's proposal keeps is replaced by the proposal "
            "(False: Eq. 43 alone, as in the paper)"
        ),
    )
    promotion: Literal["best_eval", "last"] = Field(
        "best_eval",
        description=(
            "which agent the stage stores as agent.zip: the best one of the evaluation points "
            "(never worse than the starting agent on those batches) or the last one"
        ),
    )
    promotion_cost_tol: float | None = Field(
        0.005,
        ge=0,
        le=1,
        description=(
            "the promotion gate prefers agents whose evaluation cost (Eq. 57) is at most "
            "(1 + this) x the informer's on the same batches (None: cost not considered)"
        ),
    )
    continuation_episodes: int = Field(
        20,
        ge=0,
        le=1000,
        description=(
            "batches of the evaluation on the continuation of the training stream (the "
            "drifted disturbance, the filter as training left it); 0 switches it off"
        ),
    )


class ExplorationConfig(_Frozen):
    """The exploration study over the post-pretraining policy log-std."""

    log_stds: Annotated[
        tuple[Annotated[float, Field(ge=-20, le=2)], ...], AfterValidator(_distinct)
    ] = Field(
        (-3.0, -2.0, -1.0, 0.0),
        min_length=1,
        max_length=50,
        description="values of online.log_std_init to compare (flows/exploration.py)",
    )
