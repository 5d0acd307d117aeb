"""Kalman filters of the hierarchical informer on the lifted incremental model.

The filtered quantity is the whole-batch deviation trajectory ``x̂ ∈ R^{N n_x}``. The
batch-to-batch filter (Eqs. 27-33) predicts with ``x̂ + Ψ_u Δu`` and ``P + Q_k`` and updates
once per batch with all online and lab measurements; the within-batch filter (Eqs. 35-41)
predicts with one column of ``Ψ_u`` and ``Q(t)`` per step and updates with that step's
online measurement. Both share :func:`kf_update`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ilcirl_core.plant import FloatArray


class KalmanUpdate(NamedTuple):
    """Result of one measurement update."""

    x: FloatArray
    P: FloatArray
    K: FloatArray
    innovation: FloatArray
    S: FloatArray


def step_noise_covariances(
    Psi_d: FloatArray, R_w: FloatArray, R_v: FloatArray, N: int
) -> FloatArray:
    """Per-step process noise ``Q(t) = Ψ_d(t) (R_w + 2 R_v) Ψ_d(t)ᵀ`` (Eq. 36).

    Returns
    -------
    numpy.ndarray
        Shape ``(N, N n_x, N n_x)``; their sum is the batch ``Q_k`` of Eq. 28.
    """
    nd = Psi_d.shape[1] // N
    Rd = np.atleast_2d(R_w) + 2.0 * np.atleast_2d(R_v)
    cols = Psi_d.reshape(Psi_d.shape[0], N, nd).transpose(1, 0, 2)  # (N, N nx, nd)
    return np.einsum("tia,ab,tjb->tij", cols, Rd, cols)


def batch_noise_covariance(
    Psi_d: FloatArray, R_w: FloatArray, R_v: FloatArray, N: int
) -> FloatArray:
    """Batch-to-batch process noise ``Q_k = Ψ_d diag(R_w + 2 R_v) Ψ_dᵀ`` (Eq. 28)."""
    nd = Psi_d.shape[1] // N
    Rd = np.atleast_2d(R_w) + 2.0 * np.atleast_2d(R_v)
    return Psi_d @ np.kron(np.eye(N), Rd.reshape(nd, nd)) @ Psi_d.T


def kf_predict(
    x: FloatArray, P: FloatArray, Psi_u: FloatArray, du: FloatArray, Q: FloatArray | None
) -> tuple[FloatArray, FloatArray]:
    """Prediction ``x̂ + Ψ_u Δu`` and ``P + Q`` (Eqs. 27-28 batch-wise, 35-36 per step)."""
    x_new = x + Psi_u @ np.ravel(du)
    return x_new, (P if Q is None else P + Q)


def kf_update(
    x: FloatArray, P: FloatArray, L: FloatArray, e: FloatArray, R: FloatArray
) -> KalmanUpdate:
    """Measurement update with gain, Joseph-form covariance (Eqs. 29-33, 37-41).

    Parameters
    ----------
    x, P
        Prior estimate and covariance.
    L
        Measurement map (``[Ω; Γ]`` batch-wise, ``F H(t)`` per step).
    e
        Innovation ``z − L x̂`` (Eq. 29 / Eq. 37).
    R
        Measurement-noise covariance.

    Returns
    -------
    KalmanUpdate
        Posterior ``x``, ``P``, the gain ``K``, the innovation and its covariance ``S``.

    Notes
    -----
    The covariance is the Joseph form
    ``(I − K L) P (I − K L)ᵀ + K R Kᵀ``, evaluated as
    ``P − K L P − (K L P)ᵀ + K S Kᵀ`` (an identity for any ``K``), which costs
    ``O(n² m)`` instead of ``O(n³)`` and stays symmetric positive semi-definite.
    """
    PLt = P @ L.T
    S = L @ PLt + R  # Eq. 30 / 38
    K = np.linalg.solve(S, PLt.T).T  # Eq. 31 / 39 (S symmetric)
    x_new = x + K @ e  # Eq. 32 / 40
    KLP = K @ PLt.T
    P_new = P - KLP - KLP.T + K @ S @ K.T  # Eq. 33 / 41, Joseph form
    P_new = 0.5 * (P_new + P_new.T)
    return KalmanUpdate(x_new, P_new, K, e, S)


def kf_update_selected(
    x: FloatArray, P: FloatArray, idx: FloatArray, e: FloatArray, R: FloatArray
) -> KalmanUpdate:
    """:func:`kf_update` for a measurement map that selects entries ``idx`` of ``x``.

    Same result as ``kf_update(x, P, I[idx], e, R)`` without forming the selection matrix
    (the within-batch ``L(t) = F H(t)`` of Eq. 37 is such a selection).
    """
    PLt = P[:, idx]
    S = PLt[idx, :] + R
    K = np.linalg.solve(S, PLt.T).T
    x_new = x + K @ e
    KLP = K @ PLt.T
    P_new = P - KLP - KLP.T + K @ S @ K.T
    P_new = 0.5 * (P_new + P_new.T)
    return KalmanUpdate(x_new, P_new, K, e, S)
