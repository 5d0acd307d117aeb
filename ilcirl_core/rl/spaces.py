"""Action and observation scaling between the plant and the agent.

Action scaling
    The agent's output ``r`` follows the paper's tanh-and-scaling convention
    ``[-1, 1] ↔ [u_lb, u_ub]`` per input: ``u = u_lb + (r + 1)/2 · (u_ub − u_lb)``. SB3
    clips a Box action to the declared box before ``env.step``, and a nominal input can sit
    at the bottom of its range, so an imitation reward computed on a clipped action is flat
    below the bound and the policy mean can drift under it. We therefore declare the wider
    box ``[-RAW_ACTION_BOUND, RAW_ACTION_BOUND]`` to SB3, map the *raw* value with the same
    linear scaling, use that unclipped input in the imitation / fusion *rewards*, and clip
    to the bounds only the input that reaches θ, the fusion and the plant.

Observation (Section 4.1.4)
    The Kalman-filtered estimate of the state at the current step, ``(x̂ − center) /
    half_range`` with the plant's ``obs_center`` and ``obs_half_range``, optionally with the
    normalized time ``t/N`` and with features of the disturbance information the same filter
    holds (``ppo.observation``, :func:`filter_features`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

from ilcirl_core.config import ExperimentConfig
from ilcirl_core.ltv import LTVModel
from ilcirl_core.plant import BatchPlant, FloatArray, fields_state

#: half-width of the Box declared to SB3 (raw units; ±1 is the input range)
RAW_ACTION_BOUND = 3.0


def input_from_raw(raw: Any, u_lb: Any, u_ub: Any) -> FloatArray:
    """Map the agent's raw output to inputs, ``[-1, 1] ↔ [u_lb, u_ub]`` (not clipped)."""
    lb, ub = np.asarray(u_lb, float), np.asarray(u_ub, float)
    return lb + (np.asarray(raw, dtype=float) + 1.0) * 0.5 * (ub - lb)


def raw_from_input(u: Any, u_lb: Any, u_ub: Any) -> FloatArray:
    """Inverse of :func:`input_from_raw`."""
    lb, ub = np.asarray(u_lb, float), np.asarray(u_ub, float)
    return 2.0 * (np.asarray(u, dtype=float) - lb) / (ub - lb) - 1.0


def raw_action_space(nu: int) -> gym.spaces.Box:
    """The Box declared to SB3: ``[-RAW_ACTION_BOUND, RAW_ACTION_BOUND]^n_u``, float32."""
    return gym.spaces.Box(-RAW_ACTION_BOUND, RAW_ACTION_BOUND, shape=(nu,), dtype=np.float32)


class FilterState(Protocol):
    """What the observation reads from a Kalman filter (the informer or the lean filter)."""

    @property
    def model(self) -> LTVModel: ...
    @property
    def x_hat(self) -> FloatArray: ...
    @property
    def u_cur(self) -> FloatArray: ...
    def estimate(self, t: int) -> FloatArray: ...


#: filter features of the observation (see :func:`filter_features`)
FEATURES: tuple[str, ...] = ("tracked_ahead_free", "product_free")


def free_prediction(filt: FilterState, t: int, rows: np.ndarray) -> FloatArray:
    """Entries ``rows`` of the filter's whole-batch deviation estimate with the effect of the
    remaining planned inputs removed: ``x̂ − Ψ_u[:, t:] (u_cur − u_nom)[t:]``.

    ``x̂`` refers to ``u_cur``, the inputs applied so far followed by the previous batch's
    (the informer's plan); subtracting their effect from step ``t`` on leaves what the filter
    knows of the disturbance and of the inputs already applied — and nothing of the previous
    batch's plan, so an agent observing it is no batch-to-batch integrator of its own inputs.
    """
    model = filt.model
    N, nu = model.N, model.u_nom.shape[1]
    tc = min(t, N - 1) * nu
    du = np.asarray(filt.u_cur, float)[tc:] - model.u_nom.reshape(-1)[tc:]
    return np.asarray(filt.x_hat, float)[rows] - model.Psi_u[rows, tc:] @ du


def filter_features(
    filt: FilterState, t: int, plant: BatchPlant, features: tuple[str, ...], horizon: int
) -> FloatArray:
    """The disturbance information the Kalman filter holds at step ``t``, for the agent.

    From the filter's state and the LTV model only, so the lean controller (filter + numpy
    actor, no QP) computes the same vector:

    * ``tracked_ahead_free``: the free prediction (:func:`free_prediction`) of the tracked
      state's deviation at steps ``t+1..t+h`` (``h = horizon``; steps past ``N`` repeat
      step ``N``), in the plant's ``track_unit``;
    * ``product_free``: the free prediction of the product's deviation at the batch end, in
      the plant's ``product_unit``.
    """
    rows, units = feature_rows(t, filt.model.N, filt.model.nx, plant, features, horizon)
    return features_at(filt, t, rows, units)


def feature_rows(
    t: int, N: int, nx: int, plant: BatchPlant, features: tuple[str, ...], horizon: int
) -> tuple[np.ndarray, FloatArray]:
    """The entries of ``x̂`` that :func:`filter_features` reads at step ``t`` and their units.

    Returns
    -------
    tuple
        Rows of the whole-batch estimate (``N n_x``) and, per row, its unit.
    """
    rows: list[int] = []
    units: list[float] = []
    for f in features:
        if f == "tracked_ahead_free":
            rows += [(min(t + j, N) - 1) * nx + plant.i_tracked for j in range(1, horizon + 1)]
            units += [plant.track_unit] * horizon
        elif f == "product_free":
            rows.append((N - 1) * nx + plant.i_product)
            units.append(plant.product_unit)
        else:
            raise ValueError(f"unknown observation feature {f!r}; allowed: {FEATURES}")
    return np.asarray(rows), np.asarray(units)


def features_at(filt: FilterState, t: int, rows: np.ndarray, units: FloatArray) -> FloatArray:
    """:func:`filter_features` from the rows and units of :func:`feature_rows`."""
    if not rows.size:
        return np.zeros(0)
    return free_prediction(filt, t, rows) / units


@dataclass(frozen=True)
class ObservationScaler:
    """The agent's observation: the scaled filtered state, time, filter features.

    ``(x̂(t) − center)/half_range``; with ``observe_time`` the normalized time
    ``t/N ∈ [0, 1]``; then :func:`filter_features` (``features``, ``horizon``). Values are
    clipped to ``±OBS_BOUND`` so they always lie in the declared observation space.
    """

    center: tuple[float, ...]
    half_range: tuple[float, ...]
    observe_time: bool = False
    steps: int = 40
    features: tuple[str, ...] = ()
    horizon: int = 3
    plant: BatchPlant | None = None

    OBS_BOUND = 10.0

    def __post_init__(self) -> None:
        unknown = [f for f in self.features if f not in FEATURES]
        if unknown:
            raise ValueError(f"unknown observation features {unknown}; allowed: {FEATURES}")
        if self.features and self.plant is None:
            raise ValueError("filter features need the plant (tracked and product states)")

    @property
    def dim(self) -> int:
        """Observation length."""
        n_feat = sum(self.horizon if f == "tracked_ahead_free" else 1 for f in self.features)
        return len(self.center) + int(self.observe_time) + n_feat

    def space(self) -> gym.spaces.Box:
        """The gymnasium observation space."""
        b = self.OBS_BOUND
        return gym.spaces.Box(-b, b, shape=(self.dim,), dtype=np.float32)

    def __getstate__(self) -> dict[str, Any]:
        """Pickle the fields alone, not the arrays cached from them."""
        return fields_state(self)

    @cached_property
    def _center(self) -> FloatArray:
        """:attr:`center` as an array."""
        return np.asarray(self.center)

    @cached_property
    def _half_range(self) -> FloatArray:
        """:attr:`half_range` as an array."""
        return np.asarray(self.half_range)

    @cached_property
    def _rows(self) -> dict[tuple[int, int, int], tuple[np.ndarray, FloatArray]]:
        """:func:`feature_rows` per ``(t, N, n_x)``, filled as the steps come."""
        return {}

    def scale_state(self, x: FloatArray) -> FloatArray:
        """``(x − center)/half_range`` for one state or a trajectory (float64)."""
        return (np.asarray(x, float) - self._center) / self._half_range

    def _state_part(self, x_est: FloatArray, t: int) -> FloatArray:
        """The scaled state and, with ``observe_time``, ``t/N`` (float64, not clipped)."""
        obs = self.scale_state(x_est)
        if self.observe_time:
            obs = np.append(obs, t / self.steps)
        return obs

    def _bounded(self, obs: FloatArray) -> np.ndarray:
        """``obs`` clipped to ``±OBS_BOUND``, as float32."""
        return np.clip(obs, -self.OBS_BOUND, self.OBS_BOUND).astype(np.float32)

    def __call__(self, x_est: FloatArray, t: int) -> np.ndarray:
        """Observation (float32) of the state estimate ``x_est`` at step ``t`` alone (no
        filter features: for the state-only observation)."""
        return self._bounded(self._state_part(x_est, t))

    def observe(self, filt: FilterState, t: int) -> np.ndarray:
        """The observation at step ``t`` from a filter: estimate, time, filter features.

        Clipped and rounded to float32 once for all parts (the same numbers as each part on
        its own: float32 → float64 is exact).
        """
        obs = self._state_part(filt.estimate(t), t)
        if not self.features:
            return self._bounded(obs)
        assert self.plant is not None  # checked in __post_init__
        key = (t, filt.model.N, filt.model.nx)
        if key not in self._rows:
            self._rows[key] = feature_rows(*key, self.plant, self.features, self.horizon)
        extra = features_at(filt, t, *self._rows[key])
        return self._bounded(np.concatenate((obs, extra)))


def make_scaler(cfg: ExperimentConfig, plant: BatchPlant) -> ObservationScaler:
    """The observation of ``plant`` under ``cfg`` (``ppo.observe_time``, ``ppo.observation``,
    ``ppo.observation_horizon``, ``time.steps``)."""
    return ObservationScaler(
        center=tuple(float(c) for c in plant.obs_center),
        half_range=tuple(float(h) for h in plant.obs_half_range),
        observe_time=cfg.ppo.observe_time,
        steps=cfg.time.steps,
        features=tuple(cfg.ppo.observation),
        horizon=cfg.ppo.observation_horizon,
        plant=plant,
    )
