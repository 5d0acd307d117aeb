"""The solvers of the informer's QP (:class:`ilcirl_core.qp.ILCQP`), each behind one interface.

Each solves ``min ½ zᵀ H z + gᵀ z`` s.t. ``lo ≤ [z; A z] ≤ hi`` with ``H`` and ``A`` fixed once
(:class:`QPBackend`): DAQP's dense dual active set called directly and warm-started from the
previous solve's active set (:class:`DaqpBackend`, the default), or a CasADi ``conic`` plugin
(:class:`ConicBackend`: qpOASES, the reference; OSQP; DAQP through CasADi). Every solution is
accepted only if it is primal feasible (:func:`feasible`; :class:`~ilcirl_core.qp.ILCQP`
makes the same check as one product with ``[I; A]`` and :func:`within_bounds`).
"""

from __future__ import annotations

import math
from contextlib import nullcontext
from typing import Protocol

import casadi as ca
import daqp
import numpy as np

from ilcirl_core._native import quiet_native_stdout
from ilcirl_core.plant import FloatArray

#: primal feasibility tolerance of the acceptance check of every solution
FEASIBILITY_TOL = 1e-6


#: solver names: ``daqp`` (direct, warm-started), CasADi conic plugins, ``conic:<plugin>``
QP_SOLVERS = ("daqp", "qpoases", "osqp", "conic:daqp", "conic:qpoases", "conic:osqp")


def feasible(
    z: FloatArray, A: FloatArray, lo: FloatArray, hi: FloatArray, tol: float = FEASIBILITY_TOL
) -> bool:
    """Whether ``lo ≤ [z; A z] ≤ hi`` holds to ``tol`` (False for non-finite ``z``).

    The acceptance test of every solution: stricter than trusting a solver's status flag,
    and the only test available through CasADi's packed call.
    """
    return within_bounds(np.concatenate((z, A @ z)), lo, hi, tol)


def within_bounds(
    r: FloatArray, lo: FloatArray, hi: FloatArray, tol: float = FEASIBILITY_TOL
) -> bool:
    """Whether ``lo ≤ r ≤ hi`` holds to ``tol`` (False if ``r`` has a NaN)."""
    return bool(np.maximum(lo - r, r - hi).max() <= tol)  # nan propagates: False


class QPBackend(Protocol):
    """A solver of ``min ½ zᵀ H z + gᵀ z`` s.t. ``lo ≤ [z; A z] ≤ hi`` with fixed ``H, A``."""

    def solve(self, g: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray | None:
        """The minimizer, or None if the solver failed."""
        ...


class DaqpBackend:
    """DAQP's dense dual active set through its own Python API, set up once.

    Each solve updates only the linear term and the bounds (the factorization of ``H`` and
    ``A`` is kept) and starts from the active set of the previous solve; if that fails or
    returns a non-finite point, it is retried from the empty active set before failure is
    reported.

    Parameters
    ----------
    H, A
        Hessian ``(n, n)`` and constraint matrix ``(m_A, n)``.
    lo, hi
        Bounds at set-up, ``(n + m_A,)`` (simple bounds first).
    warm_start
        Start each solve from the previous active set (False: from the empty set).
    primal_tol
        DAQP's primal feasibility tolerance.
    """

    def __init__(
        self,
        H: FloatArray,
        A: FloatArray,
        lo: FloatArray,
        hi: FloatArray,
        *,
        warm_start: bool = True,
        primal_tol: float = 1e-9,
    ) -> None:
        self.warm_start = warm_start
        self._model = daqp.Model()
        self._cold = np.zeros(lo.size, dtype=np.intc)  # sense 0: inactive inequalities
        g0 = np.zeros(H.shape[0])
        flag, _ = self._model.setup(
            np.ascontiguousarray(H, float), g0, np.ascontiguousarray(A, float), hi, lo, self._cold
        )
        if flag < 0:
            raise ValueError(f"DAQP set-up failed (exit flag {flag}); is H positive definite?")
        self._model.settings = {"primal_tol": primal_tol}
        self.iterations = 0  # of the last solve
        self.retried = False  # whether the last solve had to start from scratch

    def solve(self, g: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray | None:
        """Solve with new ``g`` and bounds; None if DAQP fails from both starts."""
        m = self._model
        if self.warm_start:
            m.update(f=g, bupper=hi, blower=lo)
        else:
            m.update(f=g, bupper=hi, blower=lo, sense=self._cold)
        z, _, flag, info = m.solve()
        self.retried = False
        # z·z is finite exactly when every entry is (short of |z| > 1e154): one BLAS call
        if self.warm_start and (flag <= 0 or not math.isfinite(z @ z)):
            # a stale active set: a row active last time may be gone now (its bound is ±inf
            # once its step is past), which DAQP answers with NaN; retry from scratch
            m.update(sense=self._cold)
            z, _, flag, info = m.solve()
            self.retried = True
        self.iterations = int(info["iterations"])
        return z if flag > 0 else None


def _conic_options(plugin: str) -> dict:
    """Options of CasADi's ``conic`` for ``plugin`` (silent, no exception on failure)."""
    opts: dict = {"error_on_fail": False}
    if plugin == "qpoases":
        opts.update({"printLevel": "none", "sparse": False})
    elif plugin == "osqp":
        opts.update(
            {
                "osqp": {
                    "verbose": False,
                    "eps_abs": 1e-9,
                    "eps_rel": 1e-9,
                    "max_iter": 20000,
                    "polish": True,
                },
                "warm_start_primal": True,
            }
        )
    return opts


class ConicBackend:
    """A CasADi ``conic`` plugin (qpOASES, OSQP, DAQP, …) through one packed call.

    ``H`` and ``A`` are embedded as constants and the inputs (``g, lba, uba, lbx, ubx`` and
    the warm start ``x0, lam_x0, lam_a0``) packed into one vector: one numpy↔DM conversion
    per solve instead of ten (the conversions dominated the call). The solver's status is not
    exposed through the packed call; :func:`feasible` decides, and a plugin failure (which
    the packed call raises as ``RuntimeError``) is reported as None.

    Parameters
    ----------
    H, A
        Hessian ``(n, n)`` and constraint matrix ``(m_A, n)``.
    plugin
        CasADi conic plugin name.
    """

    def __init__(self, H: FloatArray, A: FloatArray, plugin: str) -> None:
        n, na = H.shape[0], A.shape[0]
        self.n, self.na = n, na
        self._A = A
        H_dm, A_dm = ca.DM(H), ca.DM(A)
        with quiet_native_stdout():  # qpOASES prints its banner when created
            solver = ca.conic(
                "ilc_qp",
                plugin,
                {"h": H_dm.sparsity(), "a": A_dm.sparsity()},
                _conic_options(plugin),
            )
        sizes = [n, na, na, n, n, n, n, na]  # g, lba, uba, lbx, ubx, x0, lam_x0, lam_a0
        packed = ca.MX.sym("qp_args", sum(sizes))
        g, lba, uba, lbx, ubx, x0, lam_x0, lam_a0 = ca.vertsplit(
            packed, [0, *np.cumsum(sizes).tolist()]
        )
        res = solver(
            h=ca.MX(H_dm),
            g=g,
            a=ca.MX(A_dm),
            lba=lba,
            uba=uba,
            lbx=lbx,
            ubx=ubx,
            x0=x0,
            lam_x0=lam_x0,
            lam_a0=lam_a0,
        )
        self._fn = ca.Function(
            "ilc_qp_packed", [packed], [ca.vertcat(res["x"], res["lam_x"], res["lam_a"])]
        )
        self._first_call = True  # qpOASES prints its banner on first use
        self._x0, self._lam_x0, self._lam_a0 = np.zeros(n), np.zeros(n), np.zeros(na)

    def solve(self, g: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray | None:
        """Solve with new ``g`` and bounds, warm-started with the last accepted solution."""
        n = self.n
        x0 = np.clip(self._x0, lo[:n], hi[:n])
        args = np.concatenate([g, lo[n:], hi[n:], lo[:n], hi[:n], x0, self._lam_x0, self._lam_a0])
        try:
            with quiet_native_stdout() if self._first_call else nullcontext():
                out = np.asarray(self._fn(np.clip(args, -1e20, 1e20))).ravel()
        except RuntimeError:  # the plugin failed inside the packed call ("Evaluation failed")
            return None
        finally:
            self._first_call = False
        z = out[:n]
        if feasible(z, self._A, lo, hi):  # warm-start only from accepted solutions
            self._x0, self._lam_x0, self._lam_a0 = z, out[n : 2 * n], out[2 * n :]
        return z


def make_backend(
    solver: str,
    H: FloatArray,
    A: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    *,
    warm_start: bool = True,
) -> QPBackend:
    """The backend named ``solver`` (one of :data:`QP_SOLVERS`) for fixed ``H`` and ``A``.

    ``warm_start`` is DAQP's (the conic plugins warm-start as CasADi does).
    """
    if solver not in QP_SOLVERS:
        raise ValueError(f"unknown QP solver {solver!r}; one of {QP_SOLVERS}")
    if solver == "daqp":
        return DaqpBackend(H, A, lo, hi, warm_start=warm_start)
    return ConicBackend(H, A, solver.removeprefix("conic:"))
