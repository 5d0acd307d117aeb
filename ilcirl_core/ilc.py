"""The hierarchical Kalman-filter ILC informer (Sections 2.3-2.4, 3.2.3; Eqs. 27-42, 57).

Batch-to-batch ILC (Eq. 34) plans a whole batch from the filtered previous batch;
within-batch ILC (Eq. 42) re-plans the remaining inputs at every step from the per-step
filtered estimate. Both solve the same QP (:class:`ilcirl_core.qp.ILCQP`: Eq. 57's economic
objective on the lifted prediction, input bounds, path constraints softened by slack).
:class:`~ilcirl_core.batch_filter.LiftedBatchFilter` is the whole-batch Kalman filter
(:mod:`ilcirl_core.batch_filter`); :class:`HierarchicalILC` runs
filter and QP as the cascade of Section 3.2.3, with the difference between the modes in one
strategy object per layer (:class:`WithinBatchLayer`, :class:`BatchToBatchLayer`).

Every per-batch component here speaks one protocol (:class:`Informer`): ``start_batch``, per
step ``action`` (or, for the bare filter, ``update``) and ``apply``, ``end_batch``, and
``estimate`` / ``estimated_trajectory``.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from ilcirl_core.batch_filter import LiftedBatchFilter
from ilcirl_core.config import DisturbanceConfig, ILCConfig
from ilcirl_core.ltv import LTVModel
from ilcirl_core.plant import BatchPlant, FloatArray
from ilcirl_core.qp import ILCQP, QPSolution


class Informer(Protocol):
    """The per-batch interface of :class:`HierarchicalILC` that the controllers use."""

    def start_batch(self) -> None:
        """Prepare a batch (prior of the cascade)."""
        ...

    def action(self, t: int, z: FloatArray | None) -> FloatArray:
        """Propose ``u_ILC(t)`` from the online measurement ``z(t)`` (None at ``t = 0``)."""
        ...

    def apply(self, t: int, u: FloatArray) -> None:
        """The input actually applied at step ``t``."""
        ...

    def end_batch(self, z_N: FloatArray, y_lab: FloatArray) -> None:
        """Close the batch with ``z(N)`` and the lab measurement."""
        ...

    def estimate(self, t: int) -> FloatArray:
        """Filtered absolute state ``x̂(t)``."""
        ...


class WithinBatchLayer:
    """Modes ``"both"`` and ``"within"``: filter and re-plan at every step (Eqs. 35-42)."""

    def start(self, ilc: HierarchicalILC) -> None:
        """The plan starts as ``u_cur`` (``u_{k−1}`` in the cascade)."""
        ilc.plan = ilc.kf.u_cur.reshape(ilc.N, ilc.nu).copy()

    def propose(self, ilc: HierarchicalILC, t: int, z: FloatArray | None) -> FloatArray:
        """Update with ``z(t)`` (Eqs. 37-41), solve Eq. 42 and propose its ``u(t)``."""
        if t > 0:
            ilc.kf.update(t, z)  # type: ignore[arg-type]
        ilc.plan = ilc.solve(t).u
        return ilc.plan[t].copy()

    def applied(self, ilc: HierarchicalILC, t: int, u: FloatArray) -> None:
        """Prediction with the applied input (Eqs. 35-36)."""
        ilc.kf.apply(t, u)

    def end(self, ilc: HierarchicalILC, z_N: FloatArray, y_lab: FloatArray) -> None:
        """Terminal online and lab updates; the posterior starts the next batch."""
        ilc.kf.end_batch(z_N, y_lab)


class BatchToBatchLayer:
    """Mode ``"b2b"``: one plan per batch, applied open loop (Eq. 34; Eqs. 27-33)."""

    def start(self, ilc: HierarchicalILC) -> None:
        """Solve Eq. 34 at ``t = 0`` and predict the whole batch with it (Eqs. 27-28)."""
        ilc.plan = ilc.solve(0).u
        ilc.kf.predict_batch(ilc.plan)
        self._Z = np.full((ilc.N, len(ilc.plant.online_outputs)), np.nan)

    def propose(self, ilc: HierarchicalILC, t: int, z: FloatArray | None) -> FloatArray:
        """Store ``z(t)`` for the batch update; propose the planned ``u(t)``."""
        if t > 0:
            self._Z[t - 1] = z
        return ilc.kf.u_cur.reshape(ilc.N, ilc.nu)[t].copy()

    def applied(self, ilc: HierarchicalILC, t: int, u: FloatArray) -> None:
        """Only a changed input moves ``x̂`` (``P`` already holds the batch's ``Q_k``)."""
        ilc.kf.shift_input(t, u)

    def end(self, ilc: HierarchicalILC, z_N: FloatArray, y_lab: FloatArray) -> None:
        """One stacked update with all of ``z_k`` and ``y_k`` (Eqs. 29-33)."""
        self._Z[ilc.N - 1] = z_N
        ilc.kf.update_batch(self._Z, y_lab)
        ilc.kf.keep_posterior()


class HierarchicalILC:
    """Kalman-filter ILC informer: batch-to-batch and within-batch layers in cascade.

    Per batch: :meth:`start_batch`, then for ``t = 0..N−1`` :meth:`action` (with the online
    measurement of step ``t`` for ``t ≥ 1``) and optionally :meth:`apply` (the input actually
    applied, if it is not the proposal), then :meth:`end_batch` with the last online and the
    lab measurement. The same object keeps learning from batch to batch.

    Parameters
    ----------
    model
        Lifted LTV model along the nominal trajectory.
    plant
        The controller's model of the plant.
    cfg
        Informer settings (``mode``: ``"both"``, ``"b2b"`` or ``"within"``; ``qp_solver``).
    noise
        Disturbance settings; its variances give ``R_w, R_v, R_m, R_n``.
    teacher
        The informer as a teacher of the agent (its training labels and fusion): its QP adds
        ``ilc.teacher_tracking_weight`` times a tracking term to Eq. 57. Every comparison
        and evaluation uses the informer without it.

    Attributes
    ----------
    kf
        The filter (:class:`~ilcirl_core.batch_filter.LiftedBatchFilter`).
    qp
        The QP (:class:`~ilcirl_core.qp.ILCQP`).
    x_hat, P, u_cur
        The filter's estimate, covariance and the inputs the estimate refers to (applied so
        far, planned after).
    plan
        Latest planned absolute inputs, ``(N, n_u)``.
    fallbacks
        QP solves in the current batch that needed slack or failed.
    fallback_history
        ``fallbacks`` of every finished batch.
    batch
        Number of finished batches.
    """

    def __init__(
        self,
        model: LTVModel,
        plant: BatchPlant,
        cfg: ILCConfig,
        noise: DisturbanceConfig,
        *,
        teacher: bool = False,
    ) -> None:
        self.model, self.plant, self.cfg = model, plant, cfg
        self.N, self.nu = model.N, plant.nu
        self.kf = LiftedBatchFilter(model, plant, cfg, noise)
        self.qp = ILCQP(
            model,
            plant,
            solver=cfg.qp_solver,
            soft_penalty=cfg.soft_state_penalty,
            move_weight=cfg.input_move_weight,
            track_weight=cfg.teacher_tracking_weight if teacher else 0.0,
        )
        self.layer: WithinBatchLayer | BatchToBatchLayer = (
            BatchToBatchLayer() if cfg.mode == "b2b" else WithinBatchLayer()
        )
        self.batch = 0
        self.fallbacks = 0
        self.fallback_history: list[int] = []
        self.plan: FloatArray = np.zeros((self.N, self.nu))  # set by the layer each batch
        self.start_batch()

    # ------------------------------------------------------------------ the filter's state
    @property
    def x_hat(self) -> FloatArray:
        """Whole-batch deviation estimate ``x̂``."""
        return self.kf.x_hat

    @property
    def P(self) -> FloatArray:
        """Covariance of ``x̂`` (a symmetric copy)."""
        return self.kf.P

    @property
    def u_cur(self) -> FloatArray:
        """Inputs ``x̂`` refers to."""
        return self.kf.u_cur

    @property
    def x_post(self) -> FloatArray:
        """Posterior ``x̂_{k|k}`` of the last finished batch."""
        return self.kf.x_post

    @property
    def P_post(self) -> FloatArray:
        """Posterior covariance ``P_{k|k}`` of the last finished batch."""
        return self.kf.P_post

    # ------------------------------------------------------------------ batch boundaries
    def start_batch(self) -> None:
        """Initialize a batch: the cascade of Section 3.2.3 (or a fresh prior, ``within``)."""
        self.kf.start_batch()
        self.t = 0
        self.fallbacks = 0
        self._pending: tuple[int, FloatArray] | None = None
        self.layer.start(self)

    def end_batch(self, z_N: FloatArray, y_lab: FloatArray) -> None:
        """Close the batch with ``z(N)`` and the lab measurement ``y(T_f)`` (Eq. 29)."""
        self._flush(self.N - 1)
        self.layer.end(self, z_N, y_lab)
        self.fallback_history.append(self.fallbacks)
        self.batch += 1

    # ------------------------------------------------------------------ per step
    def action(self, t: int, z: FloatArray | None = None) -> FloatArray:
        """Propose ``u_ILC(t)`` given the online measurement ``z(t)`` (None at ``t = 0``).

        Returns
        -------
        numpy.ndarray
            The proposed absolute input, shape ``(n_u,)``.
        """
        if not 0 <= t < self.N:
            raise ValueError(f"step t={t} outside 0..{self.N - 1}")
        if t > 0:
            self._flush(t - 1)
            if z is None:
                raise ValueError(f"action(t={t}) needs the online measurement z(t)")
        self.t = t
        proposal = self.layer.propose(self, t, z)
        self._pending = (t, proposal)
        return proposal

    def apply(self, t: int, u: FloatArray) -> None:
        """Tell the filter the input actually applied at step ``t`` (Eq. 35)."""
        if self._pending is None or self._pending[0] != t:
            raise ValueError(f"apply(t={t}) must follow action(t={t})")
        self._pending = (t, np.atleast_1d(np.asarray(u, float)))
        self._flush(t)

    def estimate(self, t: int) -> FloatArray:
        """Absolute filtered estimate of ``x(t)``, shape ``(n_x,)``."""
        return self.kf.estimate(t)

    def estimated_trajectory(self) -> FloatArray:
        """Absolute filtered trajectory ``x̂(1..N)``, shape ``(N, n_x)``."""
        return self.kf.estimated_trajectory()

    def shield(self, t: int, u: FloatArray, tol: float = 0.0) -> tuple[FloatArray, bool]:
        """The safety shield of the fusion: ``u``, or the proposal if ``u`` is unsafe.

        Call between :meth:`action` and :meth:`apply` of step ``t``. ``u`` is unsafe when the
        filter predicts, with ``u`` applied at ``t`` and the current plan after, a larger
        path-constraint violation (scaled units, rows of the steps after ``t``) than with the
        proposal, by more than ``tol``.

        Returns
        -------
        tuple
            The input to apply and whether the shield replaced ``u``.
        """
        proposal = self.plan[t].copy()
        u = np.atleast_1d(np.asarray(u, float))
        rows = self.qp.rows
        if rows.n == 0 or (u.shape == proposal.shape and bool((u == proposal).all())):
            return u, False
        plan = self.plan.reshape(-1).copy()
        sl = slice(t * self.nu, (t + 1) * self.nu)
        x_hat, u_cur = self.kf.x_hat, self.kf.u_cur
        plan[sl] = u
        unsafe = rows.violation(x_hat, u_cur, plan, t)
        if unsafe <= tol:  # the proposal's violation is ≥ 0: u cannot exceed it by more than tol
            return u, False
        plan[sl] = proposal
        if unsafe > rows.violation(x_hat, u_cur, plan, t) + tol:
            return proposal, True
        return u, False

    # ------------------------------------------------------------------ internals
    def solve(self, t: int) -> QPSolution:
        """Solve the QP at step ``t`` on the current estimate; count a fallback if needed."""
        opts: dict[str, FloatArray] = {}
        if self.cfg.input_move_reference == "nominal":  # the move term around u_nom
            opts["u_prev"] = self.model.u_nom
        if self.cfg.chance_backoff > 0:  # κ predicted standard deviations of every row
            P_pred = self.kf.P + self.kf.noise_ahead(t)  # with the disturbances still to come
            opts["tighten"] = self.cfg.chance_backoff * self.qp.row_std(P_pred)
        sol = self.qp.solve(self.kf.x_hat, self.kf.u_cur, t, **opts)
        if sol.softened or not sol.solver_ok:
            self.fallbacks += 1
        return sol

    def _flush(self, t: int) -> None:
        """Pass the pending applied input of step ``t`` to the layer (Eqs. 35-36)."""
        if self._pending is None or self._pending[0] != t:
            return
        _, u = self._pending
        self._pending = None
        self.layer.applied(self, t, u)


#: ``LiftedBatchFilter`` is re-exported: pickled controllers name it by this module
__all__ = [
    "BatchToBatchLayer",
    "HierarchicalILC",
    "Informer",
    "LiftedBatchFilter",
    "WithinBatchLayer",
]
