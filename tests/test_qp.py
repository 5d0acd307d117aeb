"""The informer's QP (ilcirl_core/qp.py): solvers agree, path constraints, two inputs.

The DAQP backend (direct, warm-started) must give qpOASES's solutions on problems recorded
from the informer running real closed-loop batches: plain ones, ones with an active
temperature bound and ones that need the slack. General path constraints are checked on a
small synthetic plant with two inputs and a nonlinear constraint against an independent
formulation solved by SciPy's SLSQP.
"""

from __future__ import annotations

from dataclasses import replace

import casadi as ca
import numpy as np
import pytest
from scipy.optimize import minimize

from ilcirl_core import stages
from ilcirl_core.config import DisturbanceConfig, ILCConfig
from ilcirl_core.disturbances import DisturbanceProcess
from ilcirl_core.ilc import HierarchicalILC
from ilcirl_core.ltv import LTVModel, ltv_model_from_matrices
from ilcirl_core.plant import BatchPlant, EconomicObjective, PathConstraints
from ilcirl_core.qp import ILCQP, QPSolution, path_rows
from ilcirl_core.qp_backends import DaqpBackend, feasible
from ilcirl_core.stages.ilc_study import run_batch
from tests.helpers import rto_ltv

#: DAQP and qpOASES solve the same strictly convex QP exactly; the brief's tolerance
DU_TOL = 1e-6  # L/s per step

# ------------------------------------------------------------------------------ recorded QPs


class Recorder:
    """Stands in for an informer's QP: solves with it and keeps every problem and solution."""

    def __init__(self, qp: ILCQP) -> None:
        self.qp = qp
        self.calls: list[tuple[np.ndarray, np.ndarray, int, QPSolution]] = []

    def solve(self, x_hat, u_cur, t, u_prev=None) -> QPSolution:
        sol = self.qp.solve(x_hat, u_cur, t, u_prev)
        self.calls.append((np.array(x_hat, copy=True), np.array(u_cur, copy=True), t, sol))
        return sol


def _recording_informer(plant):
    cfg, _, _, _, model = rto_ltv("paper")
    ilc = cfg.ilc.model_copy(update={"qp_solver": "qpoases"})
    informer = HierarchicalILC(model, plant, ilc, cfg.disturbance)
    rec = Recorder(informer.qp)
    informer.qp = rec  # type: ignore[assignment]
    return cfg, model, informer, rec


def _closed_loop_record(plant, batches: int, seed: int):
    """QPs of qpOASES-informer batches on the nonlinear plant (paper config)."""
    cfg, model, informer, rec = _recording_informer(plant)
    sim = stages.make_simulator(cfg, stages.true_plant(cfg))
    proc = DisturbanceProcess(cfg.disturbance, model.N, np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 1)
    for k in range(batches):
        if k:
            informer.start_batch()
        run_batch(
            sim,
            plant,
            cfg.disturbance,
            proc.next_batch(),
            rng.normal(size=(model.N, 2)),
            rng.normal(size=2),
            controller=informer.action,
            on_end=informer.end_batch,
        )
    return model, rec.calls, informer


def _forced_record(plant):
    """QPs after 20 steps of full cooling: the past alone puts T below 298 K (slack)."""
    _, model, informer, rec = _recording_informer(plant)
    for t in range(30):
        informer.action(t, None if t == 0 else informer.estimate(t)[[2, 3]])
        if t < 20:
            informer.apply(t, np.array([10.0]))
    return model, rec.calls, informer


@pytest.fixture(scope="module")
def recorded():
    """Three recorded sets: plain, an active upper bound of 355 K, and forced slack."""
    _, _, _, plant, _ = rto_ltv("paper")
    tight = replace(plant, x_ub=np.array([np.inf, np.inf, 355.0, np.inf]))
    return {
        "plain": (plant, *_closed_loop_record(plant, 2, seed=11)),
        "tight": (tight, *_closed_loop_record(tight, 1, seed=12)),
        "forced": (plant, *_forced_record(plant)),
    }


def _replay(qp: ILCQP, calls) -> list[tuple[QPSolution, QPSolution]]:
    return [(ref, qp.solve(x_hat, u_cur, t)) for x_hat, u_cur, t, ref in calls]


@pytest.mark.parametrize("case", ["plain", "tight", "forced"])
@pytest.mark.parametrize("warm", [True, False])
def test_daqp_reproduces_qpoases_on_recorded_problems(recorded, case, warm):
    plant, model, calls, _ = recorded[case]
    qp = ILCQP(model, plant, solver="daqp", warm_start=warm)
    assert isinstance(qp.backend, DaqpBackend) and qp.backend.warm_start == warm
    osqp = ILCQP(model, plant, solver="osqp")
    n_ref_failed = 0
    for x_hat, u_cur, t, ref in calls:
        new = qp.solve(x_hat, u_cur, t)
        assert new.solver_ok
        # the fallback count is the same: slack needed, or the solver failed
        assert new.softened == (ref.softened or not ref.solver_ok)
        if not ref.solver_ok:  # qpOASES failed (forced set): OSQP is the reference there
            n_ref_failed += 1
            ref = osqp.solve(x_hat, u_cur, t)
            assert ref.solver_ok
        assert np.abs(new.u - ref.u).max() <= DU_TOL
        assert new.slack == pytest.approx(ref.slack, abs=1e-7)
        assert new.objective == pytest.approx(ref.objective, rel=1e-9, abs=1e-9)
    assert n_ref_failed <= 1


def test_recorded_sets_cover_the_cases(recorded):
    # the tight set has an active bound, the forced set needed slack, the plain set neither
    _, model, calls, _ = recorded["tight"]
    T_max = [
        (model.x_nom[1:].ravel() + x + model.Psi_u @ (s.u.ravel() - u)).reshape(-1, 4)[t:, 2].max()
        for x, u, t, s in calls
        if not s.softened
    ]
    assert max(T_max) == pytest.approx(355.0, abs=1e-6)
    _, _, calls, informer = recorded["forced"]
    n_soft = sum(s.softened for *_, s in calls)
    assert n_soft >= 5 and informer.fallbacks == n_soft
    assert not any(s.softened for *_, s in recorded["plain"][2])


def test_a_solutions_objective_is_that_of_its_own_problem(recorded):
    """The objective is computed when read: later solves must not change an earlier one's."""
    plant, model, calls, _ = recorded["plain"]
    qp = ILCQP(model, plant, solver="daqp")
    sols = [qp.solve(x_hat, u_cur, t) for x_hat, u_cur, t, _ in calls[:10]]
    for (x_hat, u_cur, _, _), sol in zip(calls[:10], sols, strict=True):
        assert sol.objective == qp.objective(x_hat, u_cur, sol.u)
    assert len({sol.objective for sol in sols}) == 10


def test_reactor_rows_are_the_temperature_entries_exactly():
    _, _, _, plant, model = rto_ltv("paper")
    rows = path_rows(model, plant)
    iT = plant.state_index("T")
    sel = np.arange(model.N) * model.nx + iT
    np.testing.assert_array_equal(rows.Psi_h, model.Psi_u[sel])
    np.testing.assert_array_equal(rows.h_nom, model.x_nom[1:, iT])
    x = np.random.default_rng(0).normal(size=model.N * model.nx)
    np.testing.assert_array_equal(rows.J @ x, x[sel])
    assert rows.n_h == 1
    np.testing.assert_array_equal(rows.lb, 298.0)
    np.testing.assert_array_equal(rows.ub, 378.0)


class FailingBackend:
    def solve(self, g, lo, hi):
        return None


class WrongBackend:
    def solve(self, g, lo, hi):
        return np.full(g.size, 1e3)  # violates the input bounds


@pytest.mark.parametrize("backend", [FailingBackend(), WrongBackend()])
def test_solver_failure_keeps_the_current_plan_and_counts(backend):
    cfg, _, _, plant, model = rto_ltv("paper")
    informer = HierarchicalILC(model, plant, cfg.ilc, cfg.disturbance)
    informer.qp = ILCQP(model, plant, backend=backend)
    u_cur = informer.u_cur.copy()
    u_cur[5] = 12.0  # outside the bounds: the fallback clips it
    informer.kf.u_cur[:] = u_cur
    informer.action(0)
    assert informer.fallbacks == 1
    expected = np.clip(u_cur, 0.0, 10.0)
    np.testing.assert_array_equal(informer.plan.ravel(), expected)
    sol = informer.qp.solve(informer.x_hat, u_cur, 7)
    assert not sol.solver_ok and sol.softened
    np.testing.assert_array_equal(sol.u.ravel()[:7], u_cur[:7])  # the past stays


def test_feasibility_check():
    A = np.array([[1.0, 1.0]])
    lo, hi = np.array([0.0, 0.0, -np.inf]), np.array([1.0, 1.0, 1.5])
    assert feasible(np.array([0.5, 0.5]), A, lo, hi)
    assert not feasible(np.array([1.0, 1.0]), A, lo, hi)  # row violated
    assert not feasible(np.array([-0.1, 0.5]), A, lo, hi)  # bound violated
    assert feasible(np.array([1.0, 0.5 + 5e-7]), A, lo, hi)  # within tolerance
    assert not feasible(np.array([np.nan, 0.5]), A, lo, hi)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_daqp_retries_from_scratch_when_the_warm_start_returns_a_non_finite_point(bad):
    H, A = np.eye(2), np.array([[1.0, 1.0]])
    lo, hi = np.array([-10.0, -10.0, -np.inf]), np.array([10.0, 10.0, 0.5])
    backend = DaqpBackend(H, A, lo, hi)
    real = backend._model

    calls: list[list[str]] = []

    class StaleOnce:  # the warm-started solve answers with one non-finite entry
        def update(self, **kw):
            calls.append(sorted(kw))
            real.update(**kw)

        def solve(self):
            z, f, flag, info = real.solve()
            if len(calls) == 1:
                z = z.copy()
                z[1] = bad
            return z, f, flag, info

    backend._model = StaleOnce()  # type: ignore[assignment]
    z = backend.solve(np.array([-1.0, -1.0]), lo, hi)
    np.testing.assert_allclose(z, [0.25, 0.25])  # min ½|z|² − 1ᵀz on z₁ + z₂ ≤ 0.5
    assert backend.retried
    assert calls == [["blower", "bupper", "f"], ["sense"]]


# -------------------------------------------------------------- a plant with two inputs

N2, NX2, NU2 = 12, 3, 2
C_MAX = 1.15  # bound on the nonlinear path constraint x0·x1


def two_input_plant(c_max: float = C_MAX) -> BatchPlant:
    """A mildly nonlinear 3-state, 2-input batch with the path constraint ``x0 x1 ≤ c_max``."""
    x, u, d = ca.SX.sym("x", 3), ca.SX.sym("u", 2), ca.SX.sym("d", 1)
    xdot = ca.vertcat(
        -0.4 * x[0] + 0.8 * u[0] + 0.1 * d[0],
        0.3 * x[0] - 0.5 * x[1] + 0.6 * u[1],
        0.2 * x[0] * x[1],
    )
    xs = ca.SX.sym("x", 3)
    path = PathConstraints(
        h=ca.Function("h", [xs], [ca.vertcat(xs[0] * xs[1], xs[2])]),
        lb=np.array([-np.inf, 0.0]),
        ub=np.array([c_max, np.inf]),
        names=("x0x1", "x2"),
    )
    return BatchPlant(
        name="toy2",
        state_names=("a", "b", "c"),
        input_names=("u1", "u2"),
        disturbance_names=("d",),
        rhs=ca.Function("rhs", [x, u, d], [xdot]),
        x0=np.array([0.5, 0.5, 0.0]),
        u_lb=np.array([0.0, -0.5]),
        u_ub=np.array([2.0, 1.5]),
        x_lb=np.full(3, -np.inf),
        x_ub=np.full(3, np.inf),
        online_outputs=(0, 1),
        quality_outputs=(2,),
        objective=EconomicObjective(
            terminal_states=(2,), setpoints=(0.6,), terminal_weights=(20.0,), input_cost=(0.05, 0.2)
        ),
        tracked_state="a",
        product_state="c",
        obs_center=np.zeros(3),
        obs_half_range=np.ones(3),
        u_guess=np.array([0.5, 0.5]),
        path=path,
    )


def two_input_model(plant: BatchPlant, seed: int = 0) -> LTVModel:
    """Euler-discretized Jacobians of ``plant.rhs`` along a nominal trajectory (dt = 0.25)."""
    dt = 0.25
    rng = np.random.default_rng(seed)
    u_nom = np.column_stack([0.6 + 0.1 * rng.random(N2), 0.4 + 0.1 * rng.random(N2)])
    x, u, d = ca.SX.sym("x", 3), ca.SX.sym("u", 2), ca.SX.sym("d", 1)
    f = plant.rhs(x, u, d)
    jac = ca.Function(
        "rhs_jac", [x, u, d], [ca.jacobian(f, x), ca.jacobian(f, u), ca.jacobian(f, d)]
    )
    X = np.zeros((N2 + 1, NX2))
    X[0] = plant.x0
    A, Bu, Bd = np.zeros((N2, 3, 3)), np.zeros((N2, 3, 2)), np.zeros((N2, 3, 1))
    for t in range(N2):
        Ja, Jb, Jd = (np.asarray(m) for m in jac(X[t], u_nom[t], 0.0))
        A[t], Bu[t], Bd[t] = np.eye(3) + dt * Ja, dt * Jb, dt * Jd
        X[t + 1] = X[t] + dt * np.asarray(plant.rhs(X[t], u_nom[t], 0.0)).ravel()
    return ltv_model_from_matrices(A, Bu, Bd, plant.F_sel, plant.C_sel, X, u_nom)


def _slsqp_reference(plant, model, x_hat, u_cur, t):
    """The linearized QP written out independently and solved by SLSQP (free inputs only)."""
    N, nx, nu = model.N, model.nx, plant.nu
    X = model.x_nom[1:]
    # h = [x0 x1, x2]: J = [[x1, x0, 0], [0, 0, 1]] at the nominal states, by hand
    h_nom = np.column_stack([X[:, 0] * X[:, 1], X[:, 2]])
    Jh = np.zeros((N, 2, nx))
    Jh[:, 0, 0], Jh[:, 0, 1], Jh[:, 1, 2] = X[:, 1], X[:, 0], 1.0
    k = np.array([0.05, 0.2])

    dPsi = model.Psi_u.reshape(N, nx, N * nu)[:, :, t * nu :]  # ∂x(τ)/∂(free inputs)
    dh = np.einsum("tij,tjk->tik", Jh, dPsi)  # ∂h(τ)/∂(free inputs)
    kv = np.tile(k, N - t)

    def full(v):
        return np.concatenate([u_cur[: t * nu], v])

    def dx(v):
        return (x_hat + model.Psi_u @ (full(v) - u_cur)).reshape(N, nx)

    def f(v):
        cN = model.x_nom[-1, 2] + dx(v)[-1, 2]
        return 20.0 * (cN - 0.6) ** 2 + np.sum(k * full(v).reshape(N, nu) ** 2)

    def f_jac(v):
        cN = model.x_nom[-1, 2] + dx(v)[-1, 2]
        return 40.0 * (cN - 0.6) * dPsi[-1, 2] + 2.0 * kv * v

    def g(v):  # ≥ 0: c_max − h_0 and h_1 − 0 for the steps after t
        h = h_nom + np.einsum("tij,tj->ti", Jh, dx(v))
        return np.concatenate([C_MAX - h[t:, 0], h[t:, 1]])

    g_jac = np.concatenate([-dh[t:, 0], dh[t:, 1]])
    ref = minimize(
        f,
        u_cur[t * nu :],
        jac=f_jac,
        method="SLSQP",
        bounds=list(zip(np.tile(plant.u_lb, N - t), np.tile(plant.u_ub, N - t), strict=True)),
        constraints=[{"type": "ineq", "fun": g, "jac": lambda v: g_jac}],
        options={"ftol": 1e-15, "maxiter": 1000},
    )
    assert ref.success, ref.message
    return ref, g


@pytest.mark.parametrize("solver", ["daqp", "qpoases"])
@pytest.mark.parametrize("t", [0, 4])
def test_two_input_qp_with_a_nonlinear_path_constraint_matches_slsqp(solver, t):
    plant = two_input_plant()
    model = two_input_model(plant)
    qp = ILCQP(model, plant, solver=solver)
    assert qp.H.shape == (N2 * NU2 + 1,) * 2 and qp.nc == 2 * N2
    u_cur = model.u_nom.ravel()
    x_hat = 0.05 * model.Psi_d @ np.ones(N2)
    sol = qp.solve(x_hat, u_cur, t)
    assert sol.solver_ok and not sol.softened
    ref, g = _slsqp_reference(plant, model, x_hat, u_cur, t)
    u = sol.u.ravel()
    np.testing.assert_array_equal(u[: t * NU2], u_cur[: t * NU2])
    np.testing.assert_allclose(u[t * NU2 :], ref.x, atol=2e-5)
    assert sol.objective <= ref.fun + 1e-9
    assert np.all(g(u[t * NU2 :]) >= -1e-7)  # the hand-written constraints hold
    assert g(u[t * NU2 :])[: N2 - t].min() < 1e-6  # x0·x1 ≤ c_max is active
    # and the unconstrained plan would break it: the constraint matters
    loose = ILCQP(model, two_input_plant(c_max=np.inf), solver=solver).solve(x_hat, u_cur, t)
    assert g(loose.u.ravel()[t * NU2 :]).min() < -1e-3


def test_two_input_objective_weights_each_input():
    plant = two_input_plant()
    model = two_input_model(plant)
    qp = ILCQP(model, plant)
    k = np.tile([0.05, 0.2], N2)
    G = model.Psi_u[(N2 - 1) * NX2 + 2]  # c(N) row of Ψ_u
    np.testing.assert_allclose(np.diag(qp.H)[:-1] - 2 * 20.0 * G**2, 2 * k, rtol=1e-12)
    rng = np.random.default_rng(1)
    x_hat, u_cur, u = rng.normal(size=N2 * NX2), model.u_nom.ravel(), rng.random(N2 * NU2)
    cN = model.x_nom[-1, 2] + x_hat[-1] + G @ (u - u_cur)
    assert qp.objective(x_hat, u_cur, u) == pytest.approx(
        20.0 * (cN - 0.6) ** 2 + 0.05 * np.sum(u[0::2] ** 2) + 0.2 * np.sum(u[1::2] ** 2),
        rel=1e-12,
    )


@pytest.mark.parametrize("mode", ["both", "b2b", "within"])
def test_informer_runs_a_two_input_plant(mode):
    # the linear lifted model as the plant with a repetitive disturbance: every mode works
    # with two inputs, keeps the input bounds and learns (the cascade) across batches
    plant = two_input_plant()
    model = two_input_model(plant)
    noise = DisturbanceConfig(v=1e-4, w=0.0, m=1e-6, n=1e-6, random_walk=False)
    informer = HierarchicalILC(model, plant, ILCConfig(mode=mode, qp_solver="daqp"), noise)
    dbar = np.full(N2, 0.8)

    def states(U):  # x(1..N) of the plant; x(t) depends on U[0..t-1] only
        return model.x_nom[1:] + model.predict(U - model.u_nom, dbar)

    costs = []
    for k in range(4):
        if k:
            informer.start_batch()
        U = np.zeros((N2, NU2))
        for t in range(N2):
            z = None if t == 0 else states(U)[t - 1, [0, 1]]
            U[t] = informer.action(t, z)
            assert np.all(U[t] >= plant.u_lb - 1e-9) and np.all(U[t] <= plant.u_ub + 1e-9)
        X = states(U)
        informer.end_batch(X[-1, [0, 1]], X[-1, [2]])
        np.testing.assert_allclose(informer.u_cur, U.ravel(), rtol=0, atol=0)
        costs.append(plant.objective.value(X[-1], U))
    assert informer.batch == 4 and len(informer.fallback_history) == 4
    # the filter knows the last batch: its estimate is the plant's trajectory
    np.testing.assert_allclose(informer.estimated_trajectory(), X, atol=1e-3)
    if mode == "within":
        return
    # the cascade learns the repetitive disturbance: its last batch is the optimum with the
    # disturbance known exactly, and it keeps the linearized path constraint
    opt = ILCQP(model, plant).solve(model.Psi_d @ dbar, model.u_nom.ravel(), 0)
    assert costs[-1] == pytest.approx(opt.objective, rel=1e-3)
    np.testing.assert_allclose(U, opt.u, atol=1e-3 if mode == "both" else 1e-5)
    rows = informer.qp.rows
    h = rows.h_nom + rows.J @ (X - model.x_nom[1:]).ravel()
    assert np.all(h <= rows.ub + 1e-4)


def _tracking_cost(qp: ILCQP, x_hat: np.ndarray, u_cur: np.ndarray, u: np.ndarray) -> float:
    """Predicted Σ_τ (δx_tr(τ))² of plan ``u`` (independent of the QP's tracking term)."""
    pred = x_hat + qp.model.Psi_u @ (np.ravel(u) - np.ravel(u_cur))
    return float(np.sum(pred[qp._tr_rows] ** 2))


def test_teacher_tracking_term_trades_economics_for_tracking(recorded):
    """λ = 0 is the paper's QP; a larger λ plans closer to the nominal tracked state, at a
    higher Eq.-57 objective; and it is a minimum of the objective plus the term."""
    plant, model, calls, _ = recorded["plain"]
    x_hat, u_cur, t, _ = calls[len(calls) // 3]
    plans = {}
    for lam in (0.0, 0.01, 1.0):
        qp = ILCQP(model, plant, track_weight=lam)
        plans[lam] = qp.solve(x_hat, u_cur, t)
    paper = ILCQP(model, plant).solve(x_hat, u_cur, t)
    np.testing.assert_allclose(plans[0.0].u, paper.u, atol=1e-12)
    ref = ILCQP(model, plant)
    track = [_tracking_cost(ref, x_hat, u_cur, plans[lam].u) for lam in (0.0, 0.01, 1.0)]
    econ = [ref.objective(x_hat, u_cur, plans[lam].u) for lam in (0.0, 0.01, 1.0)]
    assert track[0] > track[1] > track[2]
    assert econ[0] < econ[1] < econ[2]
    # optimality: no small feasible move of the free inputs lowers objective + term
    lam, qp = 1.0, ILCQP(model, plant, track_weight=1.0)
    u = plans[lam].u.ravel()

    def total(v: np.ndarray) -> float:
        N = model.N
        return ref.objective(x_hat, u_cur, v) + lam / N * _tracking_cost(ref, x_hat, u_cur, v)

    rng = np.random.default_rng(0)
    for _ in range(20):
        dv = np.zeros_like(u)
        dv[t:] = 1e-4 * rng.standard_normal(len(u) - t)
        v = np.clip(u + dv, plant.u_lb[0], plant.u_ub[0])
        assert total(v) >= total(u) - 1e-9


def test_only_the_teacher_informer_has_the_tracking_term():
    cfg, _, _, plant, model = rto_ltv("paper")
    assert cfg.ilc.teacher_tracking_weight > 0
    paper = HierarchicalILC(model, plant, cfg.ilc, cfg.disturbance)
    teacher = HierarchicalILC(model, plant, cfg.ilc, cfg.disturbance, teacher=True)
    assert paper.qp.track_weight == 0.0
    assert teacher.qp.track_weight == cfg.ilc.teacher_tracking_weight
