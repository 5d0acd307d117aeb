"""The fusion of Algorithm 2 (Eqs. 43-44) and the rewards (Eqs. 58-60, Table 3).

Inputs are vectors of ``n_u`` values. Differences between the agent's and the informer's
inputs are measured per input in the plant's ``input_scale`` (one unit of the paper's
cooling-water flow for its plant, so that Eq. 44's gain 1.1 and Eq. 58's ``|u_ILC − a|``
are the paper's), and the fusion weight θ of Eq. 44 is element-wise.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

import numpy as np

from ilcirl_core.plant import FloatArray

#: Table 3: upper bounds of |x − x_ref| (in the plant's ``track_unit``, strict "<") and
#: their discrete rewards
TABLE3_BOUNDS: tuple[float, ...] = (0.05, 0.1, 0.5, 1.0, 2.0, 3.5, 5.0)
TABLE3_REWARDS: tuple[float, ...] = (300.0, 100.0, 50.0, 0.0, -5.0, -20.0, -50.0, -100.0)


def schedule(k: int, K: int) -> float:
    """The hand-over schedule ``(K − k)/K`` of Eq. 44 / Algorithm 2 line 9, clipped to [0, 1].

    ``k`` is the 1-based episode index (Algorithm 2 counts ``k = 1..K``); episodes beyond
    ``K`` give the agent full authority.
    """
    if K <= 0:
        raise ValueError(f"K={K} must be positive")
    return min(1.0, max(0.0, (K - k) / K))


def theta_weight(
    a: Any, u_ilc: Any, k: int, K: int, gain: float = 1.1, scale: Any = 1.0
) -> FloatArray:
    """Fusion weight of the informer per input (Eq. 44, Algorithm 2 line 9).

    ``θ_i = (1 − exp(−gain·|a_i − u_ILC,i| / scale_i)) · (K − k)/K``.
    """
    diff = np.abs(np.asarray(a, float) - np.asarray(u_ilc, float)) / np.asarray(scale, float)
    return (1.0 - np.exp(-gain * diff)) * schedule(k, K)  # Eq. 44


def fused_input(
    a: Any,
    u_ilc: Any,
    theta: Any,
    u_lb: Any,
    u_ub: Any,
) -> FloatArray:
    """Applied input ``u = θ·u_ILC + (1 − θ)·a`` (Eq. 43), clipped to ``[u_lb, u_ub]``."""
    theta = np.asarray(theta, float)
    u = theta * np.asarray(u_ilc, float) + (1.0 - theta) * np.asarray(a, float)  # Eq. 43
    return np.clip(u, u_lb, u_ub)


def fuse(
    a: Any,
    u_ilc: Any,
    k: int,
    K: int,
    *,
    gain: float,
    scale: Any,
    u_lb: Any,
    u_ub: Any,
    theta_override: float | None = None,
    shield: Callable[[FloatArray], tuple[FloatArray, bool]] | None = None,
) -> tuple[FloatArray, FloatArray, bool]:
    """The fusion step of Algorithm 2 (lines 9-10): ``(applied u, θ, shielded)``.

    ``a`` is the agent's input clipped to the bounds; θ follows Eq. 44 at episode ``k`` of
    ``K`` unless ``theta_override`` fixes it (1: informer alone, 0: agent alone). With a
    ``shield`` (:meth:`ilcirl_core.ilc.HierarchicalILC.shield`), an unsafe fused input is
    replaced by the informer's proposal and θ is 1. The one definition used by the online
    environment and by the deployable fused controller.
    """
    a = np.asarray(a, float)
    if theta_override is None:
        theta = theta_weight(a, u_ilc, k, K, gain, scale)
    else:
        theta = np.full(a.shape, float(theta_override))
    u = fused_input(a, u_ilc, theta, u_lb, u_ub)
    if shield is not None:
        u, hit = shield(u)
        if hit:
            return u, np.ones_like(theta), True
    return u, theta, False


def discrete_reward(abs_error: float) -> float:
    """Table 3's discrete reward ``r_d`` for an error in the plant's ``track_unit``."""
    e = abs(float(abs_error))
    for bound, reward in zip(TABLE3_BOUNDS, TABLE3_REWARDS, strict=False):
        if e < bound:
            return reward
    return TABLE3_REWARDS[-1]


def imitation_distance(a_raw_input: Any, u_ilc: Any, scale: Any = 1.0) -> float:
    """``Σ_i |u_ILC,i − a_i| / scale_i`` on the *unclipped* agent input."""
    diff = np.asarray(u_ilc, float) - np.asarray(a_raw_input, float)
    return float((np.abs(diff) / np.asarray(scale, float)).sum())


def imitation_reward(
    a_raw_input: Any, u_ilc: Any, kind: Literal["abs", "squared"], scale: Any = 1.0
) -> float:
    """Pretraining reward on the *unclipped* agent input.

    ``−|u_ILC − a|`` (Eq. 58, ``kind="abs"``) or ``−(u_ILC − a)²`` (Algorithm 1 line 10),
    summed over the inputs in their ``scale``.
    """
    diff = (np.asarray(u_ilc, float) - np.asarray(a_raw_input, float)) / np.asarray(scale, float)
    return -float(np.sum(np.abs(diff))) if kind == "abs" else -float(np.sum(diff**2))


def online_reward(
    a_raw_input: Any,
    u_ilc: Any,
    track_error: float,
    alpha: float,
    beta: float,
    scale: Any = 1.0,
) -> float:
    """Online IL-CIRL reward ``r = α·(−|a − u_ILC|) + β·r_d`` (Eqs. 59-60, Alg. 2 line 12).

    The continuous term is read as a penalty (Algorithm 2) and computed on the unclipped
    agent input so it keeps a gradient below the input bounds; ``track_error`` is in the
    plant's ``track_unit``.
    """
    return alpha * -imitation_distance(a_raw_input, u_ilc, scale) + beta * discrete_reward(
        track_error
    )


def baseline_reward(track_error: float, beta: float, tracking_weight: float) -> float:
    """Reward of the plain-PPO baseline: ``β·r_d − w·e²``.

    "Classical PPO" has no informer, so the imitation term of Eq. 60 is replaced by a
    continuous tracking term on the same signal as Table 3 (the tracked state against its
    nominal trajectory, ``e`` in the plant's ``track_unit``); the same ``β`` weighs ``r_d``
    as in IL-CIRL and ``w`` is ``online.baseline_tracking_weight``. The continuous term gives
    a gradient everywhere, where ``r_d`` is flat beyond Table 3's last threshold.
    """
    e = float(track_error)
    return beta * discrete_reward(e) - tracking_weight * e**2
