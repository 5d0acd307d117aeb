"""The informer's economic QP (Eqs. 34 and 42 with the objective of Eq. 57).

Decision variables are the absolute inputs ``u ∈ R^{N n_u}`` of the whole batch and one
slack ``s``. With the lifted prediction ``x̂(·|t) = x̂ + Ψ_u (u − u_cur)``:

.. math::

    \\min_{u, s} \\sum_j W_j (x_{nom,j}(N) + c_jᵀ x̂(N|t) − x_{j,sp})^2
    + \\sum_i k_i \\sum_\\tau u_i(\\tau)^2 + ρ (s + s^2)

subject to ``u_lb ≤ u ≤ u_ub``, the past fixed (``u(τ) = u_cur(τ)`` for ``τ < t``), ``s ≥ 0``
and, for every step ``τ > t``, the path constraints linearized along the nominal trajectory,
softened by the one slack (an exact ℓ∞ penalty, zero whenever the hard rows can hold):

.. math::

    lb − s ≤ h(x_{nom}(τ)) + J_h(x_{nom}(τ)) [x̂(τ) + Ψ_u(τ, ·)(u − u_cur)] ≤ ub + s

The Hessian and the constraint matrix are the same at every step and in every batch; only the
linear term and the bounds change. :class:`ILCQP` builds them once and hands them to one of
the solvers of :mod:`ilcirl_core.qp_backends` (:data:`~ilcirl_core.qp_backends.QP_SOLVERS`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from ilcirl_core.ltv import LTVModel
from ilcirl_core.plant import BatchPlant, FloatArray
from ilcirl_core.qp_backends import QPBackend, make_backend, within_bounds

#: a solve whose slack exceeds this needed the soft constraints (counted as a fallback)
SLACK_TOL = 1e-6


@dataclass(frozen=True)
class QPSolution:
    """One ILC QP solve.

    Attributes
    ----------
    u
        Planned absolute inputs, shape ``(N, n_u)``.
    slack
        Largest path-constraint violation the plan accepts (0 when the hard rows hold).
    objective
        Eq. 57 at the plan (without the slack penalty), computed when read: the informer's
        step does not need it.
    softened
        True if any path constraint needed slack (hard problem infeasible or nearly so).
    solver_ok
        False if the solver failed (the plan is then the current plan clipped to bounds).
    """

    u: FloatArray
    slack: float
    softened: bool
    solver_ok: bool
    _cost: Callable[[], float] = field(repr=False, compare=False)

    @property
    def objective(self) -> float:
        """Eq. 57 at the plan (without the slack penalty)."""
        return self._cost()


@dataclass(frozen=True)
class PathRows:
    """The path constraints linearized along the nominal trajectory, stacked over steps.

    Row ``r = (τ − 1) n_h + j`` is constraint ``j`` at step ``τ = 1..N`` (step-major, so the
    rows of the steps ``≤ t`` are the first ``t n_h``).

    Attributes
    ----------
    h_nom
        ``h(x_nom(τ))``, shape ``(N n_h,)``.
    J
        Block-diagonal lifted Jacobian ``diag(J_h(x_nom(1)), …, J_h(x_nom(N)))``,
        shape ``(N n_h, N n_x)``.
    Psi_h
        Sensitivity of the rows to the inputs, ``J Ψ_u``, shape ``(N n_h, N n_u)``.
    lb, ub
        Bounds per row, shape ``(N n_h,)``.
    n_h
        Rows per step.
    """

    h_nom: FloatArray
    J: FloatArray
    Psi_h: FloatArray
    lb: FloatArray
    ub: FloatArray
    n_h: int

    @property
    def n(self) -> int:
        """Number of rows ``N n_h``."""
        return int(self.h_nom.size)

    def value(self, x_hat: FloatArray, u_cur: FloatArray, u: FloatArray) -> FloatArray:
        """The linearized ``h`` of every row under plan ``u``, shape ``(N n_h,)``."""
        return self.h_nom + self.J @ x_hat + self.Psi_h @ (np.ravel(u) - np.ravel(u_cur))

    def violation(self, x_hat: FloatArray, u_cur: FloatArray, u: FloatArray, t: int) -> float:
        """The largest predicted violation (scaled units, ``≥ 0``) of the rows of the steps
        after ``t`` under plan ``u``."""
        if self.n == 0:
            return 0.0
        v = self.value(x_hat, u_cur, u)[t * self.n_h :]
        lo, hi = self.lb[t * self.n_h :], self.ub[t * self.n_h :]
        return float(np.maximum(np.maximum(lo - v, v - hi), 0.0).max())


def path_rows(model: LTVModel, plant: BatchPlant) -> PathRows:
    """Linearize ``plant.constraints`` along ``model.x_nom`` for steps ``1..N``.

    For state bounds ``h(x) = x_j`` the Jacobian is a selection and the rows are exactly the
    bounded entries of the lifted prediction. Every row is divided by its
    :attr:`~ilcirl_core.plant.PathConstraints.scales` entry, so that the QP's one slack
    softens all rows by the same number of their units, and its bounds are tightened by the
    row's :attr:`~ilcirl_core.plant.PathConstraints.backoffs` entry (0 unless set).
    """
    N, nx = model.N, model.nx
    cons = plant.constraints
    n_h = cons.n
    X = model.x_nom[1:]  # x_nom(1..N)
    if n_h == 0:
        empty = np.zeros(0)
        return PathRows(empty, np.zeros((0, N * nx)), np.zeros((0, N * plant.nu)), empty, empty, 0)
    sc = cons.scales
    h_nom = (cons.value(X) / sc).reshape(-1)  # (N n_h,), step-major
    Jx = cons.jacobian(X) / sc[None, :, None]  # (N, n_h, n_x)
    J = np.zeros((N * n_h, N * nx))
    for i in range(N):
        J[i * n_h : (i + 1) * n_h, i * nx : (i + 1) * nx] = Jx[i]
    return PathRows(
        h_nom=h_nom,
        J=J,
        Psi_h=J @ model.Psi_u,
        lb=np.tile((np.asarray(cons.lb, float) + cons.backoffs) / sc, N),
        ub=np.tile((np.asarray(cons.ub, float) - cons.backoffs) / sc, N),
        n_h=n_h,
    )


def qp_hessian(
    G: FloatArray, W: FloatArray, k: FloatArray, move_weight: FloatArray | float, rho: float
) -> FloatArray:
    """Constant Hessian of the QP in ``(u, s)``, shape ``(N n_u + 1,) * 2``.

    ``2 (Gᵀ diag(W) G + diag(k) + w_m I)`` for the inputs (Eq. 57; ``k`` per entry of ``u``)
    and ``2ρ`` for the slack.
    """
    n = G.shape[1]
    H = np.zeros((n + 1, n + 1))
    H[:n, :n] = 2.0 * (G.T @ (W[:, None] * G) + np.diag(k + move_weight))
    H[n, n] = 2.0 * rho
    return H


def constraint_matrix(Psi_h: FloatArray) -> FloatArray:
    """Rows ``Ψ_h u + s ≥ lo`` and ``Ψ_h u − s ≤ hi``, shape ``(2 n_c, N n_u + 1)``."""
    nc, n = Psi_h.shape
    A = np.zeros((2 * nc, n + 1))
    A[:nc, :n] = Psi_h
    A[:nc, n] = 1.0
    A[nc:, :n] = Psi_h
    A[nc:, n] = -1.0
    return A


class ILCQP:
    """The economic ILC QP of Eqs. 34/42 with objective Eq. 57, built once (module docstring).

    Parameters
    ----------
    model
        Lifted LTV model.
    plant
        Plant: objective, input bounds and path constraints.
    solver
        One of :data:`~ilcirl_core.qp_backends.QP_SOLVERS`: ``"daqp"`` (direct, warm-started
        active set; the fastest), ``"qpoases"`` (CasADi conic, the reference) or ``"osqp"``
        (ADMM; slower and less accurate on this small dense problem), or ``"conic:<plugin>"``.
    soft_penalty
        ρ, the slack penalty.
    move_weight
        Optional weight on ``‖u − u_prev‖²``, each input's change in its ``input_scale``
        (0 gives Eq. 57 exactly).
    track_weight
        λ of an optional tracking term ``λ/N Σ_τ ((x_tr(τ) − x_tr,nom(τ))/track_unit)²`` on
        the plant's tracked state (0: Eq. 57 exactly). A teacher's option: it shapes the
        labels the agent learns from; the reported objective stays Eq. 57.
    warm_start
        Start DAQP from the previous solve's active set (False: from the empty set).
    backend
        A ready backend to use instead of ``solver`` (e.g. one that fails, in tests).

    Attributes
    ----------
    H, A
        Hessian and constraint matrix in ``z = (u, s)``.
    G
        Terminal sensitivity ``c_jᵀ Ψ_u`` of the objective's terminal states, ``(n_term, N n_u)``.
    rows
        The linearized path constraints (:class:`PathRows`).
    """

    def __init__(
        self,
        model: LTVModel,
        plant: BatchPlant,
        *,
        solver: str = "daqp",
        soft_penalty: float = 1e6,
        move_weight: float = 0.0,
        track_weight: float = 0.0,
        warm_start: bool = True,
        backend: QPBackend | None = None,
    ) -> None:
        N, nx, nu = model.N, model.nx, plant.nu
        self.N, self.nx, self.nu = N, nx, nu
        self.model, self.plant = model, plant
        obj = plant.objective
        self.term_rows = np.array([(N - 1) * nx + j for j in obj.terminal_states], dtype=int)
        self.x_term_nom = model.x_nom[-1, list(obj.terminal_states)]
        self.G = model.Psi_u[self.term_rows]  # c_jᵀ Ψ_u, (n_term, N n_u)
        self.W = np.asarray(obj.terminal_weights, float)
        self.c = obj.linear_weights()  # linear terminal costs c_j
        self.sp = np.asarray(obj.setpoints, float)
        self.k = np.tile(obj.input_weights(nu), N)  # k_i per entry of u
        # the move weight per input, in the plant's input scale: w / scale_i² per entry of u
        self.move_weight = np.tile(float(move_weight) / plant.input_scales**2, N)
        self._has_move = bool(np.any(self.move_weight))
        self.rho = float(soft_penalty)
        self.rows = path_rows(model, plant)
        self.nc, self.nv = self.rows.n, N * nu + 1
        self.H = qp_hessian(self.G, self.W, self.k, self.move_weight, self.rho)
        # the optional tracking term λ/N Σ_τ ((x_tr(τ) − x_tr,nom(τ)) / unit)² of a teacher:
        # the prediction x̂_tr + G_tr (u − u_cur) (past rows constant), so H stays constant
        self.track_weight = float(track_weight)
        self._tr_rows = np.array([i * nx + plant.i_tracked for i in range(N)])
        self._G_tr = model.Psi_u[self._tr_rows] / plant.track_unit
        # 2 λ/N G_trᵀ, the tracking term's share of g = 2 λ/N G_trᵀ a_tr (and of H)
        self._G_tr_g = 2.0 * (self.track_weight / N) * self._G_tr.T
        if self.track_weight > 0:
            n = N * nu
            self.H[:n, :n] += self._G_tr_g @ self._G_tr
        self.A = constraint_matrix(self.rows.Psi_h)
        self._z_Az = np.vstack([np.eye(self.nv), self.A])  # [z; A z] in one product
        self._u_lb, self._u_ub = np.tile(plant.u_lb, N), np.tile(plant.u_ub, N)
        self._lo, self._hi = self._bound_templates()
        self._row_lb, self._row_ub = self._row_templates()
        self._g = np.zeros(self.nv)
        self._g[-1] = self.rho  # ρ s
        # views of the parts of g and of the bounds that each solve writes
        n, nv, nc = N * nu, self.nv, self.nc
        self._g_u, self._lo_u, self._hi_u = self._g[:n], self._lo[:n], self._hi[:n]
        self._lo_rows, self._hi_rows = self._lo[nv : nv + nc], self._hi[nv + nc :]
        # the affine data of one solve in two products: [a; base] = offset + X x̂ − U u_cur
        self._n_term = n_term = len(self.term_rows)
        sel = np.zeros((n_term, N * nx))
        sel[np.arange(n_term), self.term_rows] = 1.0
        self._X_map = np.vstack([sel, self.rows.J])
        self._U_map = np.vstack([self.G, self.rows.Psi_h])
        self._offset = np.concatenate([self.x_term_nom - self.sp, self.rows.h_nom])
        self._GtW2 = 2.0 * self.G.T * self.W  # g_u = 2 Gᵀ W a + Gᵀ c
        self._Gtc = self.G.T @ self.c
        self.solver_name = solver if backend is None else type(backend).__name__
        self.backend = backend or make_backend(
            solver, self.H, self.A, self._lo, self._hi, warm_start=warm_start
        )

    def _bound_templates(self) -> tuple[FloatArray, FloatArray]:
        """Bounds of ``[z; A z]`` with every row inactive: ``u`` in its box, ``s ≥ 0``."""
        n = self.N * self.nu
        lo = np.full(self.nv + 2 * self.nc, -np.inf)
        hi = np.full(self.nv + 2 * self.nc, np.inf)
        lo[:n], hi[:n] = self._u_lb, self._u_ub
        lo[n] = 0.0  # s ≥ 0
        return lo, hi

    def _row_templates(self) -> tuple[FloatArray, FloatArray]:
        """Per step ``t``, the path rows' bounds with the rows of the steps ``≤ t`` dropped
        (``−inf``/``+inf``), ``(N + 1, N n_h)`` each."""
        r = self.rows
        lb, ub = np.tile(r.lb, (self.N + 1, 1)), np.tile(r.ub, (self.N + 1, 1))
        for t in range(self.N + 1):
            lb[t, : t * r.n_h], ub[t, : t * r.n_h] = -np.inf, np.inf
        return lb, ub

    def _affine(self, x_hat: FloatArray, u_cur: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The data of one solve that depend on ``x̂`` and ``u_cur``.

        Returns
        -------
        a
            Terminal residual at ``u = 0``: ``x_nom(N) + x̂_N − G u_cur − x_sp`` (Eq. 57's
            terminal error is ``a + G u``).
        base
            Path rows at ``u = 0``: ``h(x_nom) + J x̂ − Ψ_h u_cur`` (the rows are
            ``base + Ψ_h u``).
        """
        c = self._X_map @ x_hat
        c -= self._U_map @ u_cur
        c += self._offset
        return c[: self._n_term], c[self._n_term :]

    def _linear_term(
        self, a: FloatArray, u_cur: FloatArray, u_prev: FloatArray | None
    ) -> FloatArray:
        """``g``: Eq. 57's terminal terms ``2 Gᵀ W a + Gᵀ c`` (and the move term) for ``u``,
        ρ for ``s``."""
        g_u = self._g_u  # the u part of self._g
        np.dot(self._GtW2, a, out=g_u)
        g_u += self._Gtc
        if self._has_move:
            ref = u_cur if u_prev is None else np.asarray(u_prev, float).reshape(-1)
            g_u -= 2.0 * self.move_weight * ref
        return self._g

    def row_std(self, P: FloatArray) -> FloatArray:
        """Standard deviation of every linearized path row under a covariance ``P`` of ``x̂``.

        ``sqrt(diag(J P Jᵀ))`` in the rows' scaled units, shape ``(N n_h,)``; ``J`` is block
        diagonal, so only the diagonal blocks of ``P`` enter.
        """
        N, nx, r = self.N, self.nx, self.rows
        if r.n == 0:
            return np.zeros(0)
        Jb = r.J.reshape(N, r.n_h, N, nx)[np.arange(N), :, np.arange(N)]  # (N, n_h, n_x)
        Pb = np.asarray(P).reshape(N, nx, N, nx)[np.arange(N), :, np.arange(N)]  # (N, nx, nx)
        var = np.einsum("thi,tij,thj->th", Jb, Pb, Jb)
        return np.sqrt(np.clip(var, 0.0, None)).reshape(-1)

    def _qp_bounds(
        self, t: int, base: FloatArray, u_cur: FloatArray, tighten: FloatArray | None = None
    ) -> None:
        """Bounds at step ``t``: past inputs fixed, path rows of the steps after ``t``
        (each row tightened by ``tighten``, if given)."""
        lo_u, hi_u, past = self._lo_u, self._hi_u, t * self.nu
        lo_u[:], hi_u[:] = self._u_lb, self._u_ub
        lo_u[:past] = hi_u[:past] = u_cur[:past]  # u(τ) = u_cur(τ), τ < t
        if self.nc == 0:
            return
        # lb ≤ base + Ψ_h u ≤ ub, softened: Ψ_h u + s ≥ lb − base and Ψ_h u − s ≤ ub − base;
        # the rows of the steps ≤ t are dropped: their bounds in the templates are ∓inf
        np.subtract(self._row_lb[t], base, out=self._lo_rows)
        np.subtract(self._row_ub[t], base, out=self._hi_rows)
        if tighten is not None:
            self._lo_rows += tighten
            self._hi_rows -= tighten

    def solve(
        self,
        x_hat: FloatArray,
        u_cur: FloatArray,
        t: int,
        u_prev: FloatArray | None = None,
        tighten: FloatArray | None = None,
    ) -> QPSolution:
        """Solve the shrinking-horizon QP at step ``t`` (``t = 0`` is the batch-wise Eq. 34).

        Parameters
        ----------
        x_hat
            Filtered deviation trajectory ``x̂`` (``N n_x``) consistent with ``u_cur``.
        u_cur
            Inputs ``x̂`` refers to: applied ones for steps ``< t``, planned after.
        t
            Current step; inputs ``u(0..t−1)`` stay fixed.
        u_prev
            Reference for the optional move penalty (defaults to ``u_cur``).
        tighten
            Per path row (``N n_h``, scaled units, ``≥ 0``), a margin from both bounds for
            this solve only (e.g. κ :meth:`row_std`); None: the rows as they are.

        Returns
        -------
        QPSolution
            The plan; on solver failure the current plan clipped to the bounds.
        """
        N, nu = self.N, self.nu
        n = N * nu
        u_cur = np.asarray(u_cur, float).reshape(-1)
        x_hat = np.asarray(x_hat, float)
        a, base = self._affine(x_hat, u_cur)
        g = self._linear_term(a, u_cur, u_prev)
        if self.track_weight > 0:
            a_tr = x_hat[self._tr_rows] / self.plant.track_unit - self._G_tr @ u_cur
            g[:n] += self._G_tr_g @ a_tr
        self._qp_bounds(t, base, u_cur, tighten)
        lo, hi = self._lo, self._hi
        z = self.backend.solve(g, lo, hi)
        if z is None or not within_bounds(self._z_Az @ z, lo, hi):  # the acceptance check
            # explicit fallback: keep the current plan (past fixed), clipped to bounds
            u = np.minimum(np.maximum(u_cur, self._lo_u), self._hi_u)
            return QPSolution(u.reshape(N, nu), 0.0, True, False, partial(self._objective, a, u))
        u = np.minimum(np.maximum(z[:n], self._lo_u), self._hi_u)
        s = max(float(z[n]), 0.0)
        return QPSolution(u.reshape(N, nu), s, s > SLACK_TOL, True, partial(self._objective, a, u))

    def objective(self, x_hat: FloatArray, u_cur: FloatArray, u: FloatArray) -> float:
        """Eq. 57 for plan ``u`` under the prediction ``x̂ + Ψ_u (u − u_cur)``."""
        u_cur = np.asarray(u_cur, float).reshape(-1)
        a, _ = self._affine(np.asarray(x_hat, float), u_cur)
        return self._objective(a, u)

    def _objective(self, a: FloatArray, u: FloatArray) -> float:
        """Eq. 57: ``Σ_j W_j (a + G u)_j² + Σ_j c_j (a + G u + x_sp)_j + Σ k u²``."""
        u = np.ravel(u)
        e = a + self.G @ u
        return float(self.W @ (e * e) + self.c @ (e + self.sp) + self.k @ (u * u))
