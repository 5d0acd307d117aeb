"""Time the plant step map against scipy's solve_ivp, in the same run, and print ratios.

Run: ``.venv/bin/python benchmarks/bench_simulator.py``
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

from ilcirl_core import stages
from ilcirl_core.config import load_config


def best_of(fn, repeat: int = 5, number: int = 200) -> float:
    """Best mean wall time per call over ``repeat`` rounds of ``number`` calls, s."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - t0) / number)
    return min(times)


def main() -> None:
    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "paper.yaml")
    plant = stages.model_plant(cfg)
    sim = stages.make_simulator(cfg, plant)
    x, u, d = plant.x0, np.array([1.0]), np.array([-5.0])

    def f(_t, y):
        return np.asarray(plant.rhs(y, u, d)).ravel()

    def ivp():
        solve_ivp(f, (0.0, cfg.dt), x, method="LSODA", rtol=1e-10, atol=1e-12)

    B = 256
    X, U, D = np.tile(x, (B, 1)), np.ones((B, 1)), np.full((B, 1), -5.0)
    sim.step_batched(X, U, D)  # build the mapped function once
    t_step = best_of(lambda: sim.step(x, u, d))
    t_batched = best_of(lambda: sim.step_batched(X, U, D), number=50) / B
    t_roll = best_of(lambda: sim.rollout(np.ones(40)), number=50) / 40
    t_ivp = best_of(ivp, repeat=3, number=20)
    print(f"RK4 ({cfg.time.rk4_substeps} sub-steps) one step        : {t_step * 1e6:9.1f} µs")
    print(f"RK4 batched step (map over {B}), per batch : {t_batched * 1e6:9.1f} µs")
    print(f"RK4 rollout (mapaccum), per step          : {t_roll * 1e6:9.1f} µs")
    print(f"solve_ivp LSODA rtol 1e-10, one step      : {t_ivp * 1e6:9.1f} µs")
    print(f"ratio solve_ivp / step          : {t_ivp / t_step:8.1f}x")
    print(f"ratio solve_ivp / batched step  : {t_ivp / t_batched:8.1f}x")
    print(f"ratio solve_ivp / rollout step  : {t_ivp / t_roll:8.1f}x")


if __name__ == "__main__":
    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args()  # --help
    print(f"machine load (1, 5, 15 min) before: {os.getloadavg()} on {os.cpu_count()} cores")
    main()
    print(f"machine load (1, 5, 15 min) after: {os.getloadavg()}")
