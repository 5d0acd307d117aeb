"""Kalman filters of the hierarchical informer on the lifted incremental model.

The filtered quantity is the whole-batch deviation trajectory ``x̂ ∈ R^{N n_x}``. The
batch-to-batch filter (Eqs. 27-33) predicts with ``x̂ + Ψ_u Δu`` and ``P + Q_k`` and updates
once per batch with all online and lab measurements (:func:`kf_predict`, :func:`kf_update`,
dense). The within-batch filter (Eqs. 35-41) predicts with one column block of ``Ψ_u`` and
``Q(t) = Ψ_d(t) (R_w + 2 R_v) Ψ_d(t)ᵀ`` (rank ``n_d``) per step and updates with that step's
online measurement (rank ``n_z``): :class:`SymmetricCovariance` does both in place, as
rank-k BLAS updates of one triangle.
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numpy as np
from scipy.linalg import blas, lapack

from ilcirl_core.plant import FloatArray, IndexArray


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


def step_noise_factors(Psi_d: FloatArray, R_w: FloatArray, R_v: FloatArray, N: int) -> FloatArray:
    """Factors ``V(t)`` of the per-step process noise, ``Q(t) = V(t) V(t)ᵀ`` (Eq. 36).

    ``V(t) = Ψ_d(t) M`` with ``M Mᵀ = R_w + 2 R_v`` (a symmetric square root, so a singular
    ``R_w + 2 R_v`` is fine).

    Returns
    -------
    numpy.ndarray
        Shape ``(N, n_d, N n_x)``: ``V(t)ᵀ`` for each ``t`` (so ``V(t)`` is Fortran-ordered).
    """
    nd = Psi_d.shape[1] // N
    Rd = np.atleast_2d(R_w) + 2.0 * np.atleast_2d(R_v)
    lam, E = np.linalg.eigh(0.5 * (Rd + Rd.T))
    M = E * np.sqrt(np.clip(lam, 0.0, None))  # M Mᵀ = R_w + 2 R_v
    cols = Psi_d.reshape(Psi_d.shape[0], N, nd).transpose(1, 0, 2)  # (N, N nx, nd)
    return np.ascontiguousarray(np.einsum("tia,ab->tbi", cols, M))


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
    K: FloatArray = np.asarray(np.linalg.solve(S, PLt.T).T, float)  # Eq. 31 / 39
    x_new = x + K @ e  # Eq. 32 / 40
    KLP = K @ PLt.T
    P_new = P - KLP - KLP.T + K @ S @ K.T  # Eq. 33 / 41, Joseph form
    P_new = 0.5 * (P_new + P_new.T)
    return KalmanUpdate(x_new, P_new, K, e, S)


def kf_update_selected(
    x: FloatArray, P: FloatArray, idx: IndexArray, e: FloatArray, R: FloatArray
) -> KalmanUpdate:
    """:func:`kf_update` for a measurement map that selects entries ``idx`` of ``x``.

    Same result as ``kf_update(x, P, I[idx], e, R)`` without forming the selection matrix
    (the within-batch ``L(t) = F H(t)`` of Eq. 37 is such a selection).
    """
    PLt = P[:, idx]
    S = PLt[idx, :] + R
    K: FloatArray = np.asarray(np.linalg.solve(S, PLt.T).T, float)
    x_new = x + K @ e
    KLP = K @ PLt.T
    P_new = P - KLP - KLP.T + K @ S @ K.T
    P_new = 0.5 * (P_new + P_new.T)
    return KalmanUpdate(x_new, P_new, K, e, S)


@lru_cache(maxsize=4096)
def _upper_positions(n: int, idx_bytes: bytes) -> IndexArray:
    """Where ``P[i, j]`` lives in the upper triangle of an ``n × n`` Fortran-ordered array,
    as flat positions, for every ``i`` and each ``j`` of ``idx`` (given as its ``intp``
    bytes): ``(len(idx), n)``, read-only.

    ``P[i, j] = U[i, j]`` (position ``i + j n``) for ``i ≤ j``, else ``U[j, i]`` (``j + i n``).
    """
    j = np.frombuffer(idx_bytes, dtype=np.intp)[:, None]
    i = np.arange(n)[None, :]
    pos = np.where(i <= j, i + j * n, j + i * n)
    pos.flags.writeable = False
    return pos


class SymmetricCovariance:
    """A covariance ``P`` changed in place by the rank-k updates of the within-batch filter.

    ``P`` is stored as the upper triangle of a Fortran-ordered array (the lower triangle is
    stale); :meth:`full` returns the symmetric matrix. Per step the filter needs only
    ``P Lᵀ`` (a few columns), a rank-``n_z`` measurement downdate and a rank-``n_d`` noise
    update, each ``O(n² k)`` with BLAS ``dsyrk`` on one triangle and no ``n × n`` temporary.
    (Timed on 160 × 160: ``dsyrk`` on the triangle, about 5 µs per update, against about
    20 µs for numpy's in-place ``matmul(out=)`` + subtract on the full matrix and about
    200 µs for the dense textbook step.)

    Parameters
    ----------
    P
        Initial covariance, symmetric ``(n, n)``.
    """

    def __init__(self, P: FloatArray) -> None:
        self.U = np.array(P, dtype=float, order="F")
        self.n = self.U.shape[0]

    def full(self) -> FloatArray:
        """The symmetric ``P`` (a new array, exactly symmetric)."""
        up = np.triu(self.U)
        return up + np.triu(self.U, 1).T

    def columns(self, idx: IndexArray) -> FloatArray:
        """``P[:, idx]`` read from the upper triangle, Fortran-ordered ``(n, len(idx))``."""
        idx = np.asarray(idx, dtype=np.intp)
        pos = _upper_positions(self.n, idx.tobytes())
        return np.take(self.U.ravel(order="F"), pos).T  # one gather, no Python loop

    def add(self, V: FloatArray, alpha: float = 1.0) -> None:
        """``P ← P + α V Vᵀ`` for ``V`` of shape ``(n, k)`` (Eq. 36 with ``V = V(t)``)."""
        blas.dsyrk(alpha, V, beta=1.0, c=self.U, lower=0, overwrite_c=1)

    def update_selected(self, x: FloatArray, idx: IndexArray, e: FloatArray, R: FloatArray) -> None:
        """Measurement update, in place, for a map that selects ``x[idx]`` (Eqs. 37-41).

        Parameters
        ----------
        x
            Estimate, updated in place to ``x + K e``.
        idx
            The measured entries (``L(t) = F H(t)`` of Eq. 37 selects block ``x(t)``).
        e
            Innovation ``z − L x̂`` (Eq. 37).
        R
            Measurement-noise covariance (positive definite).

        Notes
        -----
        With ``C = P Lᵀ``, ``S = L C + R = Λ Λᵀ`` (Cholesky) and ``W = C Λ⁻ᵀ``:

        .. math::

            K = C S^{-1},\\quad x ← x + W (Λ^{-1} e),\\quad P ← P − W Wᵀ = P − K S Kᵀ

        For the optimal gain ``K = P Lᵀ S⁻¹`` (Eq. 39), ``P − K S Kᵀ`` *equals* the Joseph
        form ``(I − K L) P (I − K L)ᵀ + K R Kᵀ`` and Eq. 41. Joseph's advantage is first-order
        insensitivity to an error in ``K``; here ``K`` is not stored or rounded separately, so
        the downdate loses nothing. It stays positive semi-definite because it is the Schur
        complement of ``S`` in the PSD matrix ``[[S, Cᵀ], [C, P]]`` (``S ≥ R > 0``), formed
        from the triangular factor, with rounding of order ``ε ‖P‖`` per update; the tests
        check the spectrum over many batches and the agreement with the dense Joseph form.
        """
        C = self.columns(idx)  # P Lᵀ
        S = C[idx] + R  # Eq. 38
        Lam, info = lapack.dpotrf(S, lower=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"innovation covariance not positive definite ({info})")
        W = blas.dtrsm(1.0, Lam, C, side=1, lower=1, trans_a=1)  # C Λ⁻ᵀ
        y = blas.dtrsv(Lam, np.asarray(e, float), lower=1)  # Λ⁻¹ e
        x += W @ y  # Eq. 40: K e = W Λ⁻¹ e
        blas.dsyrk(-1.0, W, beta=1.0, c=self.U, lower=0, overwrite_c=1)  # Eq. 41
