"""Choose the informer's QP solver and time the informer step, new against old.

1. Records the QPs of real paper-config batches (the informer, with today's qpOASES solver,
   in closed loop on the nonlinear plant) and solves the recorded problems, in their order,
   with every candidate: DAQP direct warm-started (the new default), DAQP direct cold, DAQP
   through CasADi's ``conic``, qpOASES through ``conic`` (today's), OSQP through ``conic``.
   Prints the median / p90 time of ``ILCQP.solve`` and the max ``|Δu|`` against qpOASES.
2. Times the informer step (the ``action`` call: prediction with the last applied input,
   measurement update, QP) of the new informer (rank-k filter + DAQP) and of the old one
   (dense filter: ``kf_update_selected`` and ``P + Q(t)`` on full matrices, qpOASES through
   ``conic``) in the same run, batch by batch on the same realizations, and their ratio.

qpOASES's own hot start with fixed matrices (``QProblem::hotstart(g, lb, ub, lbA, ubA)``) is
not reachable here: CasADi's conic interface already hot-starts, but through
``SQProblem::hotstart`` with ``H`` and ``A`` passed again, and the qpOASES Python bindings are
not installed.

Run on a quiet machine: ``.venv/bin/python benchmarks/bench_informer.py``
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from ilcirl_core import stages
from ilcirl_core.batch_filter import LiftedBatchFilter
from ilcirl_core.config import load_config
from ilcirl_core.disturbances import DisturbanceProcess
from ilcirl_core.ilc import HierarchicalILC
from ilcirl_core.kalman import kf_predict, kf_update_selected
from ilcirl_core.qp import ILCQP, QPSolution
from ilcirl_core.stages.ilc_study import run_batch

RECORDED_BATCHES = 5
TIMED_BATCHES = 20


class DenseFilter(LiftedBatchFilter):
    """The previous filter's arithmetic: dense Joseph update and ``P + Q(t)`` on full arrays."""

    def __init__(self, *args) -> None:
        super().__init__(*args)
        self.Q_t = np.einsum("tai,taj->tij", self.V_t, self.V_t)  # Q(t), stored dense

    def start_batch(self) -> None:
        super().start_batch()
        self._P = self.P

    def update(self, t, z) -> None:
        idx = self._online_idx[t - 1]
        e = np.asarray(z, float) - self.z_nom[t - 1] - self.x_hat[idx]
        up = kf_update_selected(self.x_hat, self._P, idx, e, self.R_m)
        self.x_hat, self._P = up.x, up.P

    def apply(self, t, u) -> None:
        u = np.atleast_1d(np.asarray(u, float))
        sl = slice(t * self.nu, (t + 1) * self.nu)
        self.x_hat, self._P = kf_predict(
            self.x_hat, self._P, self.model.Psi_u[:, sl], u - self.u_cur[sl], self.Q_t[t]
        )
        self.u_cur[sl] = u

    def end_batch(self, z_N, y_lab) -> None:
        self.update(self.N, z_N)
        e = np.asarray(y_lab, float) - self.y_nom - self.x_hat[self._quality_idx]
        up = kf_update_selected(self.x_hat, self._P, self._quality_idx, e, self.R_n)
        self.x_hat, self._P = up.x, up.P
        self.P = self._P
        self.keep_posterior()


class Recorder:
    """Stands in for the informer's QP; keeps every problem and qpOASES's solution."""

    def __init__(self, qp: ILCQP) -> None:
        self.qp, self.calls = qp, []

    def solve(self, x_hat, u_cur, t, u_prev=None) -> QPSolution:
        sol = self.qp.solve(x_hat, u_cur, t, u_prev)
        self.calls.append((x_hat.copy(), np.array(u_cur, copy=True), t, sol))
        return sol


def _setup():
    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "paper.yaml")
    rto = stages.run_rto(cfg)
    ltv = stages.run_ltv(cfg, rto.tables)
    plant = stages.model_plant(cfg)
    model = stages.ltv_from_tables(plant, rto.tables, ltv.tables)
    sim = stages.make_simulator(cfg, stages.true_plant(cfg))
    return cfg, plant, model, sim


def _batches(cfg, n: int, seed: int):
    proc = DisturbanceProcess(cfg.disturbance, cfg.time.steps, np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 1)
    N = cfg.time.steps
    return [(proc.next_batch(), rng.normal(size=(N, 2)), rng.normal(size=2)) for _ in range(n)]


def _run(informer, cfg, sim, plant, batch, controller=None) -> None:
    d, m, n = batch
    run_batch(
        sim,
        plant,
        cfg.disturbance,
        d,
        m,
        n,
        controller=controller or informer.action,
        on_end=informer.end_batch,
    )


def record(cfg, plant, model, sim):
    """QPs of ``RECORDED_BATCHES`` closed-loop batches of the qpOASES informer."""
    ilc = cfg.ilc.model_copy(update={"qp_solver": "qpoases"})
    informer = HierarchicalILC(model, plant, ilc, cfg.disturbance)
    rec = Recorder(informer.qp)
    informer.qp = rec  # type: ignore[assignment]
    for k, batch in enumerate(_batches(cfg, RECORDED_BATCHES, seed=0)):
        if k:
            informer.start_batch()
        _run(informer, cfg, sim, plant, batch)
    return rec.calls


def compare_solvers(calls, plant, model, rho: float) -> None:
    """Replay the recorded QPs with every candidate; time and compare with qpOASES."""
    candidates = {
        "DAQP direct, warm-started": ILCQP(model, plant, solver="daqp", soft_penalty=rho),
        "DAQP direct, cold": ILCQP(model, plant, solver="daqp", soft_penalty=rho, warm_start=False),
        "DAQP through conic": ILCQP(model, plant, solver="conic:daqp", soft_penalty=rho),
        "qpOASES through conic (today)": ILCQP(model, plant, solver="qpoases", soft_penalty=rho),
        "OSQP through conic": ILCQP(model, plant, solver="osqp", soft_penalty=rho),
    }
    n = len(calls)
    print(f"\nrecorded QPs: {n} ({RECORDED_BATCHES} paper-config batches on the nonlinear plant)")
    head = f"{'solver':32s} {'median ms':>10s} {'p90 ms':>8s} {'max |Δu| L/s':>13s}"
    print(head + f" {'fallbacks':>9s}")
    for name, qp in candidates.items():
        times, du, fb = [], 0.0, 0
        for x_hat, u_cur, t, ref in calls:
            t0 = time.perf_counter()
            sol = qp.solve(x_hat, u_cur, t)
            times.append(time.perf_counter() - t0)
            du = max(du, float(np.abs(sol.u - ref.u).max()))
            fb += sol.softened or not sol.solver_ok
        ms = np.array(times) * 1e3
        print(f"{name:32s} {np.median(ms):10.4f} {np.percentile(ms, 90):8.4f} {du:13.2e} {fb:9d}")


def time_steps(cfg, plant, model, sim) -> None:
    """Informer step (``action``), new against old, interleaved batch by batch."""
    new = HierarchicalILC(
        model, plant, cfg.ilc.model_copy(update={"qp_solver": "daqp"}), cfg.disturbance
    )
    old_cfg = cfg.ilc.model_copy(update={"qp_solver": "qpoases"})
    old = HierarchicalILC(model, plant, old_cfg, cfg.disturbance)
    old.kf = DenseFilter(model, plant, old_cfg, cfg.disturbance)
    old.start_batch()
    times: dict[str, list[float]] = {"new": [], "old": []}
    U: dict[str, list[np.ndarray]] = {"new": [], "old": []}

    def timed(name, informer):
        def controller(t, z):
            t0 = time.perf_counter()
            u = informer.action(t, z)
            times[name].append(time.perf_counter() - t0)
            U[name].append(u)
            return u

        return controller

    batch_ms = {"new": [], "old": []}
    for k, batch in enumerate(_batches(cfg, TIMED_BATCHES, seed=0)):
        for name, informer in (("old", old), ("new", new)):
            if k:
                informer.start_batch()
            t0 = time.perf_counter()
            _run(informer, cfg, sim, plant, batch, timed(name, informer))
            batch_ms[name].append((time.perf_counter() - t0) * 1e3)
    du = np.abs(np.array(U["new"]) - np.array(U["old"])).max()
    t_new, t_old = np.median(times["new"]) * 1e3, np.median(times["old"]) * 1e3
    print(f"\ninformer step (prediction + update + QP), {TIMED_BATCHES} batches x 40 steps:")
    print(f"  new (rank-k filter + DAQP warm)        median {t_new:8.4f} ms")
    print(f"  old (dense filter + qpOASES conic)     median {t_old:8.4f} ms")
    print(f"  ratio old / new                               {t_old / t_new:8.1f}x")
    print(f"  whole batch incl. plant simulation, median: new {np.median(batch_ms['new']):.2f} ms,")
    print(f"    old {np.median(batch_ms['old']):.2f} ms; max |Δu| new vs old {du:.2e} L/s")


def main() -> None:
    cfg, plant, model, sim = _setup()
    print(f"load average before: {os.getloadavg()}")
    calls = record(cfg, plant, model, sim)
    compare_solvers(calls, plant, model, cfg.ilc.soft_state_penalty)
    time_steps(cfg, plant, model, sim)
    print(f"\nload average after: {os.getloadavg()}")


if __name__ == "__main__":
    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args()  # --help
    main()
