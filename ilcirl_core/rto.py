"""Stage 1, RTO (Eq. 56): the economic optimal-control problem for the nominal trajectory.

Direct multiple shooting with CasADi ``Opti`` and IPOPT over piecewise-constant inputs on the
batch grid; the shooting constraints use the same RK4 step map as the simulator, so
re-simulating the returned inputs reproduces the returned states.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import cast

import casadi as ca
import numpy as np

from ilcirl_core.plant import BatchPlant, FloatArray
from ilcirl_core.simulate import Simulator

#: IPOPT return statuses accepted as a solution
ACCEPTED_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


class RTOError(RuntimeError):
    """The RTO solve failed; ``status`` carries IPOPT's return status."""

    def __init__(self, status: str, message: str) -> None:
        super().__init__(f"RTO solve failed with IPOPT status {status!r}: {message}")
        self.status = status


@dataclass(frozen=True)
class RTOResult:
    """The nominal trajectory and how it was obtained.

    Attributes
    ----------
    t
        Time grid, h, shape ``(N + 1,)``.
    x
        States ``x_nom(0..N)``, shape ``(N + 1, n_x)``.
    u
        Inputs ``u_nom(0..N-1)``, shape ``(N, n_u)``.
    objective
        Value of Eq. 56 at the optimum.
    status
        IPOPT return status.
    iterations
        IPOPT iterations.
    solve_time_s
        Wall time of the solve, s.
    """

    t: FloatArray
    x: FloatArray
    u: FloatArray
    objective: float
    status: str
    iterations: int
    solve_time_s: float


def _constrain(opti: ca.Opti, plant: BatchPlant, sim: Simulator, X: ca.MX, U: ca.MX) -> None:
    """Initial state, shooting gaps (Eq. 1), input bounds (Eq. 54), path constraints (Eq. 55)."""
    N = sim.steps
    opti.subject_to(X[:, 0] == plant.x0)
    d0 = ca.DM.zeros(plant.nd)
    for k in range(N):  # shooting gaps, Eq. 1 in its nonlinear form
        opti.subject_to(X[:, k + 1] == sim.step_fn(X[:, k], U[:, k], d0))
    for i in range(plant.nu):
        opti.subject_to(opti.bounded(plant.u_lb[i], U[i, :], plant.u_ub[i]))  # Eq. 54
    path = plant.constraints  # Eq. 55: any path constraint lb <= h(x) <= ub, t = 1..N
    if path.n:
        H = path.h.map(N)(X[:, 1:])  # (n_h, N)
        for r in range(path.n):
            if np.isfinite(path.lb[r]):
                opti.subject_to(H[r, :] >= path.lb[r])
            if np.isfinite(path.ub[r]):
                opti.subject_to(H[r, :] <= path.ub[r])


def _objective(plant: BatchPlant, X: ca.MX, U: ca.MX) -> ca.MX:
    """Eq. 56: terminal costs (quadratic and linear) plus the input cost."""
    obj, N = plant.objective, X.shape[1] - 1
    k_u = obj.input_weights(plant.nu)
    J = sum(k_u[i] * ca.sumsqr(U[i, :]) for i in range(plant.nu))
    terms = zip(
        obj.terminal_states, obj.setpoints, obj.terminal_weights, obj.linear_weights(), strict=True
    )
    for j, sp, w, c in terms:
        J += w * (X[j, N] - sp) ** 2 + c * X[j, N]
    return cast(ca.MX, J)  # sum() starts from the integer 0; the terms make it an MX


def solve_rto(  # long: its docstring; one NLP built and solved
    plant: BatchPlant,
    sim: Simulator,
    *,
    initial_u: float | FloatArray | None = None,
    tol: float = 1e-8,
    max_iter: int = 500,
    expand: bool = True,
) -> RTOResult:
    """Solve Eq. 56 by direct multiple shooting.

    Parameters
    ----------
    plant
        The batch process (bounds, objective, initial state).
    sim
        Simulator whose RK4 step map defines the shooting constraints.
    initial_u
        Initial guess of the input (scalar, ``(n_u,)`` or ``(N, n_u)``); the plant's
        ``u_guess`` if omitted.
    tol, max_iter
        IPOPT tolerance and iteration limit.
    expand
        Expand the NLP's MX graph (the RK4 shooting steps) into scalar SX expressions
        before solving, as every stored artifact was computed. ``False`` solves the same
        NLP on the MX graph in ~0.15 s instead of ~2.5 s on the reactor, to the same
        optimum within ~1e-13, but not bit for bit, and the RL stages downstream turn that
        difference into different agents; the stage keeps the expanded form.

    Returns
    -------
    RTOResult
        The optimal nominal trajectory.

    Raises
    ------
    RTOError
        If IPOPT does not converge to a (locally) optimal, feasible point.
    """
    N, nx, nu = sim.steps, plant.nx, plant.nu
    opti = ca.Opti()
    X = opti.variable(nx, N + 1)
    U = opti.variable(nu, N)
    _constrain(opti, plant, sim, X, U)
    J = _objective(plant, X, U)
    opti.minimize(J)
    guess = plant.u_guess if initial_u is None else np.asarray(initial_u, float)
    U0 = np.broadcast_to(np.asarray(guess, float), (N, nu)).copy()
    opti.set_initial(U, U0.T)
    opti.set_initial(X, sim.rollout(U0).T)
    opti.solver(
        "ipopt",
        {"print_time": False, "expand": expand},
        # bound_relax_factor 0: IPOPT otherwise relaxes every bound by 1e-8 (relative), and an
        # active path constraint of the nominal would then count as violated
        {
            "print_level": 0,
            "sb": "yes",
            "tol": tol,
            "max_iter": max_iter,
            "bound_relax_factor": 0.0,
        },
    )
    t0 = time.perf_counter()
    try:
        sol = opti.solve()
    except RuntimeError as err:
        stats = opti.stats()
        raise RTOError(str(stats.get("return_status", "unknown")), str(err)) from None
    elapsed = time.perf_counter() - t0
    stats = sol.stats()
    status = str(stats["return_status"])
    if status not in ACCEPTED_STATUSES:
        raise RTOError(status, "not an accepted solver status")
    x = np.asarray(sol.value(X)).reshape(nx, N + 1).T
    u = np.asarray(sol.value(U)).reshape(nu, N).T
    return RTOResult(
        t=np.linspace(0.0, sim.dt * N, N + 1),
        x=x,
        u=u,
        objective=float(sol.value(J)),
        status=status,
        iterations=int(stats["iter_count"]),
        solve_time_s=elapsed,
    )
