"""Stage 2, LTV identification (Eqs. 1-6): linearize the step map and lift it batch-wise.

Deviation variables along the RTO's nominal trajectory (``docs/method.md``):
``δx(t+1) = A(t) δx(t) + B_u(t) δu(t) + B_d(t) d(t)`` and, stacked over the batch,
``δx = Φ δx(0) + Ψ_u δu + Ψ_d d`` with ``δx = [δx(1); …; δx(N)]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ilcirl_core.plant import FloatArray
from ilcirl_core.simulate import Simulator


@dataclass(frozen=True)
class LTVModel:
    """Discrete-time LTV model along the nominal trajectory and its lifted form.

    Attributes
    ----------
    A, B_u, B_d
        Per-step matrices, shapes ``(N, n_x, n_x)``, ``(N, n_x, n_u)``, ``(N, n_x, n_d)``.
    F, C
        Online and quality output maps, ``(n_z, n_x)`` and ``(n_y, n_x)``.
    Phi, Psi_u, Psi_d
        Lifted maps of Eqs. 4-6: ``(N n_x, n_x)``, ``(N n_x, N n_u)``, ``(N n_x, N n_d)``.
    Omega, Gamma
        Lifted output maps of Eq. 4: ``(N n_z, N n_x)`` and ``(n_y, N n_x)``.
    x_nom, u_nom
        Nominal trajectory, ``(N + 1, n_x)`` and ``(N, n_u)``.
    """

    A: FloatArray
    B_u: FloatArray
    B_d: FloatArray
    F: FloatArray
    C: FloatArray
    Phi: FloatArray
    Psi_u: FloatArray
    Psi_d: FloatArray
    Omega: FloatArray
    Gamma: FloatArray
    x_nom: FloatArray
    u_nom: FloatArray

    @property
    def N(self) -> int:
        """Steps per batch."""
        return int(self.A.shape[0])

    @property
    def nx(self) -> int:
        """State dimension."""
        return int(self.A.shape[1])

    def predict(
        self, du: FloatArray, d: FloatArray | None = None, dx0: FloatArray | None = None
    ) -> FloatArray:
        """Lifted prediction ``δx = Φ δx(0) + Ψ_u δu + Ψ_d d`` (Eq. 2), shape ``(N, n_x)``."""
        out = self.Psi_u @ np.ravel(du)
        if d is not None:
            out = out + self.Psi_d @ np.ravel(d)
        if dx0 is not None:
            out = out + self.Phi @ np.ravel(dx0)
        return out.reshape(self.N, self.nx)


def linearize_step(
    sim: Simulator, x_nom: FloatArray, u_nom: FloatArray, d_nom: FloatArray | None = None
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Exact Jacobians of the discrete step map along a trajectory (Eq. 1).

    Parameters
    ----------
    sim
        Simulator whose RK4 step map is differentiated.
    x_nom
        States ``x(0..N)`` (only ``x(0..N-1)`` are used), shape ``(≥N, n_x)``.
    u_nom
        Inputs, shape ``(N, n_u)``.
    d_nom
        Disturbances, shape ``(N, n_d)``; zeros if omitted.

    Returns
    -------
    A, B_u, B_d
        Shapes ``(N, n_x, n_x)``, ``(N, n_x, n_u)``, ``(N, n_x, n_d)``.
    """
    p, N = sim.plant, sim.steps
    x = ca.SX.sym("x", p.nx)
    u = ca.SX.sym("u", p.nu)
    d = ca.SX.sym("d", p.nd)
    xn = sim.step_fn(x, u, d)
    jac = ca.Function(
        "step_jacobians", [x, u, d], [ca.jacobian(xn, x), ca.jacobian(xn, u), ca.jacobian(xn, d)]
    )
    D = np.zeros((N, p.nd)) if d_nom is None else np.asarray(d_nom, float).reshape(N, p.nd)
    Am, Bum, Bdm = jac.map(N)(np.asarray(x_nom)[:N].T, np.asarray(u_nom).reshape(N, p.nu).T, D.T)
    # map concatenates horizontally: (n_x, N n_x) -> (N, n_x, n_x)
    A = np.asarray(Am).reshape(p.nx, N, p.nx).transpose(1, 0, 2)
    B_u = np.asarray(Bum).reshape(p.nx, N, p.nu).transpose(1, 0, 2)
    B_d = np.asarray(Bdm).reshape(p.nx, N, p.nd).transpose(1, 0, 2)
    return A, B_u, B_d


def lift(
    A: FloatArray, B_u: FloatArray, B_d: FloatArray, F: FloatArray, C: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Batch-wise lifted matrices of Eqs. 4-6.

    Block ``(i, j)`` of ``Ψ_u`` (state ``x(i+1)``, input ``u(j)``) is
    ``A(i)…A(j+1) B_u(j)`` for ``i > j``, ``B_u(j)`` for ``i = j`` and 0 above.

    Returns
    -------
    Phi, Psi_u, Psi_d, Omega, Gamma
    """
    N, nx, nu = B_u.shape
    nd = B_d.shape[2]
    Phi = np.zeros((N * nx, nx))
    Psi_u = np.zeros((N * nx, N * nu))
    Psi_d = np.zeros((N * nx, N * nd))
    M = np.eye(nx)
    for i in range(N):  # Eq. 4: Φ block i = A(i)…A(0)
        M = A[i] @ M
        Phi[i * nx : (i + 1) * nx] = M
    for j in range(N):  # Eqs. 5-6, column block j by forward propagation
        bu, bd = B_u[j], B_d[j]
        for i in range(j, N):
            if i > j:
                bu, bd = A[i] @ bu, A[i] @ bd
            Psi_u[i * nx : (i + 1) * nx, j * nu : (j + 1) * nu] = bu
            Psi_d[i * nx : (i + 1) * nx, j * nd : (j + 1) * nd] = bd
    Omega: FloatArray = np.kron(np.eye(N), F).astype(float)  # Eq. 4
    Gamma = np.zeros((C.shape[0], N * nx))
    Gamma[:, (N - 1) * nx :] = C  # Eq. 4: Γ = [0 … 0 C(T)]
    return Phi, Psi_u, Psi_d, Omega, Gamma


def build_ltv_model(sim: Simulator, x_nom: FloatArray, u_nom: FloatArray) -> LTVModel:
    """Linearize along ``(x_nom, u_nom)`` and lift (Eqs. 1-6)."""
    A, B_u, B_d = linearize_step(sim, x_nom, u_nom)
    return ltv_model_from_matrices(A, B_u, B_d, sim.plant.F_sel, sim.plant.C_sel, x_nom, u_nom)


def ltv_model_from_matrices(
    A: FloatArray,
    B_u: FloatArray,
    B_d: FloatArray,
    F: FloatArray,
    C: FloatArray,
    x_nom: FloatArray,
    u_nom: FloatArray,
) -> LTVModel:
    """Assemble an :class:`LTVModel` from per-step matrices (e.g. read from an artifact)."""
    Phi, Psi_u, Psi_d, Omega, Gamma = lift(A, B_u, B_d, F, C)
    return LTVModel(
        A=A,
        B_u=B_u,
        B_d=B_d,
        F=F,
        C=C,
        Phi=Phi,
        Psi_u=Psi_u,
        Psi_d=Psi_d,
        Omega=Omega,
        Gamma=Gamma,
        x_nom=np.asarray(x_nom, float),
        u_nom=np.asarray(u_nom, float).reshape(A.shape[0], -1),
    )


def propagate_ltv(
    A: FloatArray, B_u: FloatArray, B_d: FloatArray, du: FloatArray, d: FloatArray, dx0: FloatArray
) -> FloatArray:
    """Step-by-step propagation of Eq. 1 (the recursion the lifted model stacks).

    Returns ``δx(1..N)``, shape ``(N, n_x)``.
    """
    N = A.shape[0]
    du = np.asarray(du, float).reshape(N, -1)
    d = np.asarray(d, float).reshape(N, -1)
    out = np.zeros((N, A.shape[1]))
    x = np.asarray(dx0, float)
    for t in range(N):
        x = A[t] @ x + B_u[t] @ du[t] + B_d[t] @ d[t]
        out[t] = x
    return out


def identify_ltv_from_data(
    dX: FloatArray, dU: FloatArray, D: FloatArray, *, rcond: float = 1e-12
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Least-squares identification of ``A(t), B_u(t), B_d(t)`` from perturbed batches.

    For each step ``t`` solves ``min Σ_b ||δx_b(t+1) − [A B_u B_d] [δx_b(t); δu_b(t); d_b(t)]||²``
    over the ``M`` batches. The data must excite every direction at every step (including
    the initial state, for ``A(0)``): ``M ≥ n_x + n_u + n_d``.

    Parameters
    ----------
    dX
        State deviations ``δx(0..N)``, shape ``(M, N + 1, n_x)``.
    dU
        Input deviations, shape ``(M, N, n_u)``.
    D
        Disturbances, shape ``(M, N, n_d)``.
    rcond
        Cut-off of the least-squares solve.

    Returns
    -------
    A, B_u, B_d
        Identified matrices, shapes as in :func:`linearize_step`.

    Raises
    ------
    ValueError
        If the shapes disagree or the data do not excite all directions.
    """
    dX, dU, D = (np.asarray(a, float) for a in (dX, dU, D))
    if dX.ndim != 3 or dU.ndim != 3 or D.ndim != 3:
        raise ValueError("dX, dU, D must be 3-D arrays (batch, time, component)")
    M, N1, nx = dX.shape
    N = N1 - 1
    if dU.shape[:2] != (M, N) or D.shape[:2] != (M, N):
        raise ValueError(f"dU {dU.shape} and D {D.shape} must be ({M}, {N}, ·) for dX {dX.shape}")
    nu, nd = dU.shape[2], D.shape[2]
    A = np.zeros((N, nx, nx))
    B_u = np.zeros((N, nx, nu))
    B_d = np.zeros((N, nx, nd))
    for t in range(N):
        Z = np.hstack([dX[:, t], dU[:, t], D[:, t]])  # (M, nx+nu+nd)
        theta, _, rank, _ = np.linalg.lstsq(Z, dX[:, t + 1], rcond=rcond)
        if rank < Z.shape[1]:
            raise ValueError(
                f"identify_ltv_from_data: data at step t={t} excite rank {rank} of "
                f"{Z.shape[1]} directions; use at least {Z.shape[1]} batches with independent "
                "state, input and disturbance perturbations"
            )
        A[t], B_u[t], B_d[t] = theta[:nx].T, theta[nx : nx + nu].T, theta[nx + nu :].T
    return A, B_u, B_d


@dataclass(frozen=True)
class LTVValidation:
    """How well the lifted model predicts the nonlinear plant's one-batch response.

    Attributes
    ----------
    rel_error
        Per state, ``||δx_nl − δx_lin|| / ||δx_nl||`` over all perturbed batches.
    max_abs_error
        Per state, the largest absolute prediction error.
    rms_response
        Per state, the RMS of the nonlinear response (for scale).
    """

    rel_error: FloatArray
    max_abs_error: FloatArray
    rms_response: FloatArray


def validate_ltv(
    model: LTVModel,
    sim: Simulator,
    rng: np.random.Generator,
    *,
    batches: int,
    sigma_u: float | FloatArray,
    sigma_d: float | FloatArray,
) -> LTVValidation:
    """Compare the lifted prediction with the nonlinear plant under random perturbations.

    Inputs are perturbed by ``N(0, σ_u²)`` (clipped to the input bounds) and the
    disturbance by ``N(0, σ_d²)``, independently per step (``σ_u`` one value or one per
    input, ``σ_d`` one value or one per disturbance input).
    """
    N, nx = model.N, model.nx
    p = sim.plant
    err = np.zeros((batches, N, nx))
    resp = np.zeros((batches, N, nx))
    for b in range(batches):
        u = np.clip(model.u_nom + sigma_u * rng.standard_normal(model.u_nom.shape), p.u_lb, p.u_ub)
        d = sigma_d * rng.standard_normal((N, p.nd))
        x_nl = sim.rollout(u, d)[1:] - model.x_nom[1:]
        x_lin = model.predict(u - model.u_nom, d)
        err[b], resp[b] = x_nl - x_lin, x_nl
    e2 = np.sqrt((err**2).reshape(-1, nx).sum(0))
    r2 = np.sqrt((resp**2).reshape(-1, nx).sum(0))
    return LTVValidation(
        rel_error=e2 / np.maximum(r2, 1e-300),
        max_abs_error=np.abs(err).reshape(-1, nx).max(0),
        rms_response=np.sqrt((resp**2).reshape(-1, nx).mean(0)),
    )
