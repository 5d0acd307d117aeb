"""Per-step compute of the deployable controllers, in one run.

* filter + lean policy (:class:`ilcirl_core.deploy.LeanController`: numpy actor + Kalman
  filter, no QP, no torch) against filter + informer QP (``HierarchicalILC.action``);
* the policy alone: SB3 ``predict(deterministic=True)`` against the numpy actor, and
  against ``predict`` with SB3's own switch of every module's mode on each call (what
  :meth:`~ilcirl_core.rl.ppo.TwoGroupPolicy.set_training_mode` skips).

The agent is a Table-2 policy cloned on the informer (a few seconds of BC); the compute
does not depend on the weights. Run: ``.venv/bin/python benchmarks/bench_lean_controller.py``
"""

from __future__ import annotations

import argparse
import functools
import os
import time
from pathlib import Path

import numpy as np
from stable_baselines3.common.policies import ActorCriticPolicy

from ilcirl_core import stages
from ilcirl_core.config import load_config
from ilcirl_core.deploy import LeanController, NumpyActor
from ilcirl_core.disturbances import DisturbanceProcess, measure_lab, measure_online
from ilcirl_core.ilc import HierarchicalILC
from ilcirl_core.rl import envs
from ilcirl_core.rl.bc import behaviour_clone, collect_informer_pairs
from ilcirl_core.rl.ppo import make_ppo
from ilcirl_core.rl.threads import torch_threads


def _batch(sim, plant, cfg, d, rng, act, end, times):
    x, z = sim.plant.x0.copy(), None
    for t in range(len(d)):
        t0 = time.perf_counter()
        u = act(t, z)
        times.append(time.perf_counter() - t0)
        x = sim.step(x, u, d[t])
        z = measure_online(x, plant, cfg.disturbance, rng)
    end(z, measure_lab(x, plant, cfg.disturbance, rng))


def main(batches: int = 10) -> None:  # a benchmark script: its steps in order
    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "quick.yaml")
    rto = stages.run_rto(cfg)
    ltv = stages.run_ltv(cfg, rto.tables)
    plant = stages.model_plant(cfg)
    model = stages.ltv_from_tables(plant, rto.tables, ltv.tables)
    sim = stages.make_simulator(cfg, stages.true_plant(cfg))
    with torch_threads(1):
        X, U = collect_informer_pairs(cfg, plant, model, 4, seed=0)
        agent = make_ppo(cfg, envs.PretrainEnv(cfg, model, plant), seed=0)
        behaviour_clone(
            agent, X, U, cfg.pretrain, batch_size=64, seed=0, u_lb=plant.u_lb, u_ub=plant.u_ub
        )

        lean = LeanController.from_model(agent, model, plant, cfg)
        informer = HierarchicalILC(model, plant, cfg.ilc, cfg.disturbance)
        dist = DisturbanceProcess(cfg.disturbance, model.N, np.random.default_rng(0))
        t_lean: list[float] = []
        t_ilc: list[float] = []
        for k in range(batches):
            d = dist.next_batch()
            lean.start_batch()
            _batch(
                sim,
                plant,
                cfg,
                d,
                np.random.default_rng([k, 0]),
                lean.action,
                lean.end_batch,
                t_lean,
            )
            informer.start_batch()
            _batch(
                sim,
                plant,
                cfg,
                d,
                np.random.default_rng([k, 0]),
                informer.action,
                informer.end_batch,
                t_ilc,
            )

        obs = np.asarray(X[:500], np.float32)
        actor = NumpyActor(agent.policy)
        t0 = time.perf_counter()
        for o in obs:
            agent.predict(o, deterministic=True)
        t_sb3 = (time.perf_counter() - t0) / len(obs)
        t0 = time.perf_counter()
        for o in obs:
            actor(o)
        t_np = (time.perf_counter() - t0) / len(obs)
        # SB3's own mode switch, which walks every module on each predict
        agent.policy.set_training_mode = functools.partial(  # type: ignore[method-assign]
            ActorCriticPolicy.set_training_mode, agent.policy
        )
        t0 = time.perf_counter()
        for o in obs:
            agent.predict(o, deterministic=True)
        t_walk = (time.perf_counter() - t0) / len(obs)
        del agent.policy.set_training_mode
    ml, mi = float(np.median(t_lean)), float(np.median(t_ilc))
    print(f"steps timed per controller                      : {len(t_lean)}")
    print(f"filter + lean policy (numpy), median per step    : {ml * 1e3:8.3f} ms")
    print(f"filter + informer QP, median per step            : {mi * 1e3:8.3f} ms")
    print(f"ratio informer / lean                            : {mi / ml:8.1f}x")
    print(f"SB3 predict(deterministic), per call             : {t_sb3 * 1e6:8.1f} us")
    print(f"numpy actor, per call                            : {t_np * 1e6:8.1f} us")
    print(f"ratio SB3 / numpy                                : {t_sb3 / t_np:8.1f}x")
    print(f"SB3 predict, modes switched on every call        : {t_walk * 1e6:8.1f} us")


if __name__ == "__main__":
    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args()  # --help
    print(f"machine load (1, 5, 15 min) before: {os.getloadavg()} on {os.cpu_count()} cores")
    main()
    print(f"machine load (1, 5, 15 min) after: {os.getloadavg()}")
