"""The informer's whole-batch Kalman filter (Sections 2.3-2.4, 3.2.3; Eqs. 27-41).

:class:`LiftedBatchFilter` filters the lifted state of a whole batch: per step from the online
measurements, at the end of the batch from ``z(N)`` and the lab measurement, and from one
batch to the next (the prior of the cascade in :class:`ilcirl_core.ilc.HierarchicalILC`).
"""

from __future__ import annotations

import numpy as np

from ilcirl_core.config import DisturbanceConfig, ILCConfig
from ilcirl_core.kalman import (
    SymmetricCovariance,
    batch_noise_covariance,
    kf_update,
    step_noise_factors,
)
from ilcirl_core.ltv import LTVModel
from ilcirl_core.plant import BatchPlant, FloatArray


def prior_covariance(
    Psi_d: FloatArray,
    N: int,
    white: float | tuple[float, ...],
    offset: float | tuple[float, ...] = 0.0,
) -> FloatArray:
    """The prior ``P_0`` of the first batch's lifted state (not given by the paper).

    A white disturbance of variance ``white`` at every step, propagated through ``Ψ_d``
    (the ``Q_k`` of Eq. 28 with ``R_w`` that variance and no ``R_v``), plus a disturbance
    constant over the batch of variance ``offset``: ``Ψ_d (1 1ᵀ ⊗ diag(offset)) Ψ_dᵀ``.

    Parameters
    ----------
    Psi_d
        Lifted disturbance map ``(N n_x, N n_d)``.
    N
        Steps per batch.
    white, offset
        Variances in disturbance units², one for every disturbance input or one per input.

    Returns
    -------
    FloatArray
        ``P_0``, ``(N n_x, N n_x)``, with ``1e-12 I`` added so that it is positive definite.
    """
    nd = Psi_d.shape[1] // N
    nxN = Psi_d.shape[0]
    if isinstance(white, tuple):
        P0 = batch_noise_covariance(Psi_d, np.diag(white), np.zeros((nd, nd)), N)
    else:
        P0 = white * batch_noise_covariance(Psi_d, np.eye(nd), 0 * np.eye(nd), N)
    P0 = P0 + 1e-12 * np.eye(nxN)
    if np.any(np.asarray(offset) > 0):
        S = Psi_d.reshape(nxN, N, nd).sum(axis=1)  # Ψ_d (1 ⊗ I), (N n_x, n_d)
        if isinstance(offset, tuple):
            P0 = P0 + (S * np.asarray(offset)) @ S.T
        else:
            P0 = P0 + offset * (S @ S.T)
    return P0


class LiftedBatchFilter:
    """The whole-batch Kalman filter of the informer (Sections 2.3-2.4, 3.2.3).

    State: the deviation trajectory ``x̂ ∈ R^{N n_x}`` (blocks ``x(1)…x(N)``), its covariance
    ``P`` and ``u_cur``, the inputs ``x̂`` refers to. Per batch: :meth:`start_batch`, per step
    :meth:`update` with ``z(t)`` (Eqs. 37-41, ``t ≥ 1``) and :meth:`apply` with the applied
    input (Eqs. 35-36), then :meth:`end_batch` with ``z(N)`` and the lab measurement, whose
    posterior starts the next batch (the cascade; mode ``"within"`` restarts every batch from
    the prior instead). The batch-wise form (Eqs. 27-33) is :meth:`predict_batch`,
    :meth:`shift_input` and :meth:`update_batch`. Used by :class:`HierarchicalILC` and,
    without any QP, by the lean deployment controller.

    The within-batch steps are rank-k updates, in place, of ``x̂`` and of the upper triangle
    of ``P`` (:class:`~ilcirl_core.kalman.SymmetricCovariance`); :attr:`P` is the symmetric
    matrix, built when read.

    Parameters
    ----------
    model
        Lifted LTV model along the nominal trajectory.
    plant
        The controller's model of the plant (output maps).
    cfg
        Informer settings (``mode``, ``P0_scale``).
    noise
        Disturbance settings; its variances give ``R_w, R_v, R_m, R_n``.
    """

    def __init__(
        self, model: LTVModel, plant: BatchPlant, cfg: ILCConfig, noise: DisturbanceConfig
    ) -> None:
        self.model, self.plant, self.cfg = model, plant, cfg
        N, nx = model.N, model.nx
        self.N, self.nx, self.nu = N, nx, plant.nu
        nd = plant.nd
        R_w = noise.covariance("w", nd) if noise.random_walk else np.zeros((nd, nd))
        R_v = noise.covariance("v", nd)
        self.V_t = step_noise_factors(model.Psi_d, R_w, R_v, N)  # Q(t) = V(t) V(t)ᵀ, Eq. 36
        self.Q_k = batch_noise_covariance(model.Psi_d, R_w, R_v, N)  # Eq. 28
        nz, ny = len(plant.online_outputs), len(plant.quality_outputs)
        self.R_m = np.maximum(noise.covariance("m", nz), 1e-12 * np.eye(nz))
        self.R_n = np.maximum(noise.covariance("n", ny), 1e-12 * np.eye(ny))
        self.P0 = prior_covariance(model.Psi_d, N, cfg.P0_scale, cfg.P0_offset_scale)
        self.z_nom = model.x_nom[1:, list(plant.online_outputs)]  # (N, nz)
        self.y_nom = model.x_nom[-1, list(plant.quality_outputs)]
        self._online_idx = np.array([[t * nx + j for j in plant.online_outputs] for t in range(N)])
        self._quality_idx = np.array([(N - 1) * nx + j for j in plant.quality_outputs])
        self._Psi_u_rows = np.ascontiguousarray(model.Psi_u.T)  # row j = column j of Ψ_u
        self._carry = cfg.mode != "within"  # the cascade: start from the last posterior
        # posterior of the last batch (x̂_{k-1|k-1}, P_{k-1|k-1}) and its inputs u_{k-1}
        self.x_post = np.zeros(N * nx)
        self.P_post = self.P0.copy()
        self.u_last = model.u_nom.reshape(-1).copy()
        self.start_batch()

    @property
    def P(self) -> FloatArray:
        """Covariance of :attr:`x_hat`, ``(N n_x, N n_x)`` (a symmetric copy)."""
        return self._cov.full()

    @P.setter
    def P(self, value: FloatArray) -> None:
        self._cov = SymmetricCovariance(value)

    # ------------------------------------------------------------------ within-batch form
    def start_batch(self) -> None:
        """Prior of a batch: the cascade of Section 3.2.3 (or the fresh prior, ``within``)."""
        if self._carry:  # x̂_h(0|0) = x̂_{k-1|k-1}, P(0|0) = P_{k-1|k-1}, u_h(0) = u_{k-1}
            self.x_hat = self.x_post.copy()
            self.P = self.P_post
            self.u_cur = self.u_last.copy()
        else:
            self.x_hat = np.zeros(self.N * self.nx)
            self.P = self.P0
            self.u_cur = self.model.u_nom.reshape(-1).copy()

    def noise_ahead(self, t: int) -> FloatArray:
        """``Σ_{τ ≥ t} Q(τ)``: the process noise of the steps not yet applied (Eq. 36).

        ``P`` holds ``Q(τ)`` of the applied steps only, so ``P + noise_ahead(t)`` is the
        covariance of each future state when it happens (what a chance back-off needs).
        Built on first use, ``(N n_x, N n_x)``.
        """
        if not hasattr(self, "_noise_ahead"):
            Q = np.einsum("tbi,tbj->tij", self.V_t, self.V_t)  # Q(τ) = V(τ) V(τ)ᵀ
            ahead = np.zeros((self.N + 1, *Q.shape[1:]))
            ahead[: self.N] = np.cumsum(Q[::-1], axis=0)[::-1]
            self._noise_ahead = ahead
        return self._noise_ahead[t]

    def update(self, t: int, z: FloatArray) -> None:
        """Online measurement update with ``z(t)``, ``t ≥ 1`` (Eqs. 37-41), in place."""
        idx = self._online_idx[t - 1]  # L(t) = F H(t): block x(t)
        e = np.asarray(z, float) - self.z_nom[t - 1] - self.x_hat[idx]  # Eq. 37
        self._cov.update_selected(self.x_hat, idx, e, self.R_m)  # Eqs. 38-41

    def apply(self, t: int, u: FloatArray) -> None:
        """Prediction with the input applied at step ``t`` (Eqs. 35-36), in place."""
        self.shift_input(t, u)  # Eq. 35: x̂ += Ψ_u(t) (u(t) − u_cur(t))
        self._cov.add(self.V_t[t].T)  # Eq. 36: P += Ψ_d(t) (R_w + 2 R_v) Ψ_d(t)ᵀ

    def end_batch(self, z_N: FloatArray, y_lab: FloatArray) -> None:
        """Update with ``z(N)`` and the lab ``y(T_f)`` (Eq. 29's terminal part); keep it."""
        self.update(self.N, z_N)
        e = np.asarray(y_lab, float) - self.y_nom - self.x_hat[self._quality_idx]
        self._cov.update_selected(self.x_hat, self._quality_idx, e, self.R_n)
        self.keep_posterior()

    def estimate(self, t: int) -> FloatArray:
        """Absolute filtered estimate of ``x(t)`` (``x0`` at ``t = 0``), shape ``(n_x,)``."""
        if t == 0:
            return self.model.x_nom[0].copy()
        return self.model.x_nom[t] + self.x_hat[(t - 1) * self.nx : t * self.nx]

    def estimated_trajectory(self) -> FloatArray:
        """Absolute filtered trajectory ``x̂(1..N)``, shape ``(N, n_x)``."""
        return self.model.x_nom[1:] + self.x_hat.reshape(self.N, self.nx)

    # ------------------------------------------------------------------ batch-wise form
    def predict_batch(self, u: FloatArray) -> None:
        """Batch prediction with the whole plan ``u`` (Eqs. 27-28): ``x̂ + Ψ_u Δu``, ``P + Q_k``."""
        u = np.asarray(u, float).reshape(-1)
        self.x_hat = self.x_hat + self.model.Psi_u @ (u - self.u_cur)  # Eq. 27
        self.P = self.P + self.Q_k  # Eq. 28
        self.u_cur = u.copy()

    def shift_input(self, t: int, u: FloatArray) -> None:
        """``x̂ += Ψ_u(t) (u − u_cur(t))``, ``u_cur(t) = u``: the mean part of Eq. 35 alone."""
        sl = slice(t * self.nu, (t + 1) * self.nu)
        du = u - self.u_cur[sl]
        self.x_hat += np.dot(du, self._Psi_u_rows[sl])
        self.u_cur[sl] = u

    def update_batch(self, Z: FloatArray, y_lab: FloatArray) -> None:
        """One stacked update with all online ``z(1..N)`` and the lab (Eqs. 29-33).

        Parameters
        ----------
        Z
            Online measurements, ``(N, n_z)``.
        y_lab
            Lab measurement ``y(T_f)``, ``(n_y,)``.
        """
        rows = np.concatenate([self._online_idx.ravel(), self._quality_idx])
        L = np.zeros((len(rows), self.N * self.nx))
        L[np.arange(len(rows)), rows] = 1.0  # L_k = [Ω; Γ]
        z = np.concatenate([(Z - self.z_nom).ravel(), np.asarray(y_lab, float) - self.y_nom])
        nzt = self._online_idx.size
        R = np.zeros((len(rows), len(rows)))
        R[:nzt, :nzt] = np.kron(np.eye(self.N), self.R_m)
        R[nzt:, nzt:] = self.R_n  # Eq. 30
        up = kf_update(self.x_hat, self.P, L, z - L @ self.x_hat, R)  # Eqs. 29, 31-33
        self.x_hat, self.P = up.x, up.P

    def keep_posterior(self) -> None:
        """Keep ``x̂_{k|k}``, ``P_{k|k}`` and the applied inputs for the next batch."""
        self.x_post, self.P_post = self.x_hat.copy(), self.P
        self.u_last = self.u_cur.copy()
