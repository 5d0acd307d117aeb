"""The machinery the environments of :mod:`ilcirl_core.rl.envs` share: one episode = one batch.

:class:`BatchEnv` runs the informer's filter and the hierarchical ILC over a batch, builds the
observation, records the steps and keeps the seeding scheme (the seed streams below; see
:mod:`ilcirl_core.rl.envs`).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from ilcirl_core import metrics
from ilcirl_core.config import ExperimentConfig
from ilcirl_core.disturbances import DisturbanceProcess, Sensor
from ilcirl_core.ilc import HierarchicalILC
from ilcirl_core.ltv import LTVModel
from ilcirl_core.plant import BatchPlant, FloatArray
from ilcirl_core.rl import spaces

#: seed streams (second entry of the generator seed)
PRETRAIN_STREAM = 4


ONLINE_STREAM = 5


#: held-out realizations for evaluating imitation after pretraining
PRETRAIN_EVAL_STREAM = 6


#: held-out realizations of the deterministic evaluation episodes of stages 5 and 6
ONLINE_EVAL_STREAM = 7


#: held-out realizations of the final agent-vs-informer comparison (never used for a choice)
ONLINE_TEST_STREAM = 8


#: per-step records of an episode, one column per input each (``u_F``, ``a_F``, ...)
STEP_RECORDS: tuple[str, ...] = ("u", "u_ilc", "a", "theta")


class StepInfo(dict[str, Any]):
    """The ``info`` of one step: fresh values that are never changed after the step.

    SB3's ``DummyVecEnv`` deep-copies every step's infos; for values that nobody mutates a
    shallow copy is the same and costs a fraction of it (a deep copy of the arrays and of
    the episode record at the batch end took a fifth of the environment's step time).
    """

    def __deepcopy__(self, memo: dict[int, Any]) -> StepInfo:
        return StepInfo(self)


@dataclass
class _Episode:
    """Per-step records of the running episode."""

    x: list[FloatArray]
    steps: dict[str, list[FloatArray]] = field(
        default_factory=lambda: {key: [] for key in STEP_RECORDS}
    )
    rewards: list[float] = field(default_factory=list)


class BatchEnv(gym.Env[np.ndarray, np.ndarray]):
    """Shared machinery of the three environments (see the module docstring)."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012
    stream = ONLINE_STREAM

    def __init__(
        self,
        cfg: ExperimentConfig,
        model: LTVModel,
        model_plant: BatchPlant,
        *,
        seed: int | None = None,
        stream: int | None = None,
        teacher: bool = False,
    ) -> None:
        super().__init__()
        self.teacher = teacher
        if stream is not None:
            self.stream = int(stream)
        self.cfg = cfg
        self.model = model
        self.model_plant = plant = model_plant
        self.N = model.N
        self.scaler = spaces.make_scaler(cfg, plant)
        self.observation_space = self.scaler.space()
        self.action_space = spaces.raw_action_space(plant.nu)
        self.u_lb, self.u_ub = plant.u_lb.astype(float), plant.u_ub.astype(float)
        self._online_sensor = Sensor.online(plant, cfg.disturbance)  # z = F x + m (Eq. 1)
        self._lab_sensor = Sensor.lab(plant, cfg.disturbance)  # y = C x(T_f) + n
        self.scale = plant.input_scales
        self.i_tr = plant.i_tracked
        if cfg.online.reward_signal == "measured" and self.i_tr not in plant.online_outputs:
            raise ValueError(
                f"online.reward_signal='measured': the tracked state {plant.tracked_state!r} "
                f"is not measured online (online outputs: "
                f"{[plant.state_names[j] for j in plant.online_outputs]})"
            )
        self._base_seed = cfg.seed if seed is None else int(seed)
        self.informer: HierarchicalILC | None = None
        self.episode = 0  # episodes started since the last seeded reset (k, 1-based)
        self.episode_log: list[dict[str, float]] = []
        self._t = 0
        self._ep: _Episode | None = None
        self._pending_d: FloatArray | None = None
        self._shield_steps = 0

    # --------------------------------------------------------------- plant hooks
    def _plant_reset(self) -> FloatArray:
        raise NotImplementedError

    def _plant_step(self, x: FloatArray, u: FloatArray, t: int) -> FloatArray:
        raise NotImplementedError

    def _decide(self, a: FloatArray, u_ilc: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Return ``(applied u, θ)`` for the agent's clipped input ``a``."""
        raise NotImplementedError

    def _reward(self, a_raw_input: FloatArray, u_ilc: FloatArray, track_error: float) -> float:
        raise NotImplementedError

    # --------------------------------------------------------------- gym API
    def _restart(self, seed: int) -> None:
        self._base_seed = int(seed)
        self.episode = 0
        self.episode_log = []
        self.informer = HierarchicalILC(
            self.model, self.model_plant, self.cfg.ilc, self.cfg.disturbance, teacher=self.teacher
        )
        self.dist = DisturbanceProcess(
            self.cfg.disturbance,
            steps=self.N,
            nd=self.model_plant.nd,
            rng=np.random.default_rng([self._base_seed, self.stream]),
        )

    def _informer(self) -> HierarchicalILC:
        if self.informer is None or self._ep is None:
            raise RuntimeError("call reset() before step()")
        return self.informer

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start the next batch (``seed`` restarts the whole experiment sequence)."""
        super().reset(seed=seed)
        if seed is not None or self.informer is None:
            self._restart(self._base_seed if seed is None else seed)
        informer = self.informer
        if informer is None:  # pragma: no cover - _restart sets it
            raise RuntimeError("the informer was not created")
        self.episode += 1
        if self.episode > 1:
            informer.start_batch()  # the constructor already started batch 1
        self.noise_rng = np.random.default_rng([self._base_seed, self.stream, 1, self.episode])
        if self._pending_d is not None:  # a batch taken over from another env (continue_from)
            self.d, self._pending_d = self._pending_d, None
        else:
            self.d = self.dist.next_batch()  # Eq. 8, (N, n_d)
        self._x = self._plant_reset()
        self._t = 0
        self._ep = _Episode([self._x.copy()])
        self._shield_steps = 0
        self._u_ilc = np.asarray(informer.action(0, None), float)
        obs = self.scaler.observe(informer, 0)
        return obs, {"u_ilc_next": self._u_ilc.copy(), "episode": self.episode}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply one control interval; ``truncated`` is True at the end of the batch."""
        informer = self._informer()
        if self._t >= self.N:
            raise RuntimeError("the batch is over; call reset()")
        t = self._t
        raw = np.asarray(action, float).reshape(-1)
        if not np.isfinite(raw).all():  # a diverged policy: say so here, not in the plant
            raise ValueError(f"step {t}: the agent's action {raw} is not finite")
        a_raw_input = spaces.input_from_raw(raw, self.u_lb, self.u_ub)  # unclipped
        a = np.clip(a_raw_input, self.u_lb, self.u_ub)
        u_ilc = self._u_ilc
        u, theta = self._decide(a, u_ilc)
        informer.apply(t, u)  # Eq. 35: the filter sees the applied input
        self._x = self._plant_step(self._x, u, t)
        t1 = t + 1
        z = self._online_sensor.measure(self._x, self.noise_rng)
        if t1 < self.N:
            self._u_ilc = np.asarray(informer.action(t1, z), float)
        else:
            y = self._lab_sensor.measure(self._x, self.noise_rng)
            informer.end_batch(z, y)
            self._u_ilc = np.full(self.model_plant.nu, np.nan)
        x_est = informer.estimate(t1)
        reward = self._reward(a_raw_input, u_ilc, self._track_error(t1, x_est, z))
        self._record(u, u_ilc, a, theta, reward)
        self._t = t1
        obs = self.scaler.observe(informer, t1)
        info = StepInfo(
            {
                "t": t,
                "u_ilc": u_ilc,
                "u_ilc_raw": spaces.raw_from_input(u_ilc, self.u_lb, self.u_ub),
                "a": a,
                "a_raw": a_raw_input,
                "theta": theta,
                "u": u,
                "u_ilc_next": self._u_ilc.copy(),
            }
        )
        truncated = t1 >= self.N
        if truncated:
            info["episode_metrics"] = self.episode_metrics()
            info["episode_trajectory"] = self.episode_trajectory()
            self.episode_log.append(info["episode_metrics"])
        return obs, float(reward), False, truncated, info

    def _track_error(self, t1: int, x_est: FloatArray, z: FloatArray) -> float:
        """``|x_tr − x_tr,nom|`` at step ``t1`` of Table 3's signal, in the plant's unit."""
        signal = self.cfg.online.reward_signal
        if signal == "estimate":
            value = float(x_est[self.i_tr])
        elif signal == "true":
            value = float(self._x[self.i_tr])
        else:
            value = float(z[list(self.model_plant.online_outputs).index(self.i_tr)])
        ref = float(self.model.x_nom[t1, self.i_tr])
        return abs(value - ref) / self.model_plant.track_unit

    def _record(
        self, u: FloatArray, u_ilc: FloatArray, a: FloatArray, theta: FloatArray, r: float
    ) -> None:
        ep = self._ep
        if ep is None:  # pragma: no cover - step() checked it
            raise RuntimeError("call reset() before step()")
        ep.x.append(self._x.copy())
        for key, val in zip(STEP_RECORDS, (u, u_ilc, a, theta), strict=True):
            ep.steps[key].append(np.asarray(val, float).copy())
        ep.rewards.append(r)

    # --------------------------------------------------------------- metrics
    def episode_metrics(self) -> dict[str, float]:
        """Metrics of the current (finished) episode (:func:`ilcirl_core.metrics.batch_metrics`
        plus the fusion weight, the imitation error, the return and the informer's fallbacks).
        """
        informer = self._informer()
        ep = self._ep
        assert ep is not None
        steps = {k: np.asarray(v, float) for k, v in ep.steps.items()}
        out = {"episode": float(self.episode)}
        out |= metrics.batch_metrics(
            np.asarray(ep.x), steps["u"], self.model.x_nom, self.model_plant
        )
        diff = np.abs(steps["a"] - steps["u_ilc"]) / self.scale
        out |= {
            "theta_mean": float(np.mean(steps["theta"])),
            "imitation_mean": float(np.mean(np.sum(diff, axis=1))),
            "return": float(np.sum(ep.rewards)),
            "fallbacks": float(informer.fallbacks),
            "shield_steps": float(self._shield_steps),
        }
        return out

    def episode_trajectory(self) -> dict[str, FloatArray]:
        """Per-step record of the current episode: true states, and per input ``u_<name>``,
        ``u_ilc_<name>``, ``a_<name>``, ``theta_<name>`` (NaN on the last row)."""
        ep = self._ep
        if ep is None:
            raise RuntimeError("no episode has started")
        X = np.asarray(ep.x)
        out = {name: X[:, j] for j, name in enumerate(self.model_plant.state_names)}
        for key, vals in ep.steps.items():
            V = np.asarray(vals, float).reshape(len(vals), self.model_plant.nu)
            for i, name in enumerate(self.model_plant.input_names):
                out[f"{key}_{name}"] = np.append(V[:, i], np.nan)
        return out

    def informer_raw_action(self) -> np.ndarray:
        """The raw action whose input equals the informer's current proposal."""
        return spaces.raw_from_input(self._u_ilc, self.u_lb, self.u_ub).astype(np.float32)

    def continue_from(self, other: BatchEnv) -> None:
        """Take over ``other``'s experiment where it stands, between two batches.

        The informer's batch-to-batch memory (the last batch's posterior ``x̂_{k|k}``,
        ``P_{k|k}`` and its inputs ``u_k``), the disturbance process (the drifted
        repetitive part ``d̄`` and its generator) and the episode counter are copied, so the
        next ``reset()`` starts batch ``k + 1`` of the same sequence with the same
        disturbance and noise draws ``other`` would have met. If ``other`` was already reset
        for batch ``k + 1`` (SB3 resets an episode as soon as the last one ends), that
        batch's drawn disturbance is taken over as well. ``other`` is not changed.
        """
        src = other.informer
        if src is None or other._ep is None or 0 < other._t < other.N:
            raise RuntimeError("continue_from needs an env between two batches")
        self._restart(other._base_seed)
        dst = self.informer
        assert dst is not None
        dst.kf.x_post, dst.kf.P_post = src.kf.x_post.copy(), src.kf.P_post.copy()
        dst.kf.u_last = src.kf.u_last.copy()
        dst.batch = src.batch
        self.dist = copy.deepcopy(other.dist)
        pending = other._t == 0  # batch k + 1 has started: its disturbance is drawn
        self._pending_d = other.d.copy() if pending else None
        self.episode = other.episode - 1 if pending else other.episode
