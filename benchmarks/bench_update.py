"""Adam's step in torch's ``foreach`` form against its per-tensor loop, in one run.

Every optimizer the stages train with steps in the ``foreach`` form
(:class:`ilcirl_core.rl.ppo.GroupClippedAdam`, and behaviour cloning's Adam): one call per
operation over all of a group's tensors, where torch on a CPU would otherwise loop over the
tensors in Python. The two compute the same numbers; this script times both and checks
that they leave the same parameters, bit for bit:

* a Table-2 PPO update (2048 steps, 10 epochs of minibatches of 64) on the paper config's
  pretraining environment, three updates per run;
* epochs of behaviour cloning on informer pairs of that environment (minibatches of 64).

The runs alternate which form goes first; the medians of ``--repeat`` runs are printed
with their ratio and the machine's load.

Run: ``.venv/bin/python benchmarks/bench_update.py [--repeat N] [--config configs/paper.yaml]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import torch as th
from bench_online import timed_updates

from ilcirl_core import stages
from ilcirl_core.config import ExperimentConfig, load_config
from ilcirl_core.rl import envs
from ilcirl_core.rl.bc import behaviour_clone, collect_informer_pairs
from ilcirl_core.rl.ppo import GroupClippedAdam, make_ppo
from ilcirl_core.rl.threads import torch_threads, unchecked_distributions
from ilcirl_core.stages.ltv import context

ROOT = Path(__file__).resolve().parents[1]
UPDATES = 3
BC_EPOCHS = 3


def ppo_updates(cfg: ExperimentConfig, env_args: tuple, foreach: bool) -> tuple[float, list]:
    """Median seconds of a PPO update, and the parameters after ``UPDATES`` of them."""
    agent = make_ppo(cfg, envs.PretrainEnv(*env_args, seed=0), seed=0)
    given, GroupClippedAdam.foreach = GroupClippedAdam.foreach, foreach
    try:
        with timed_updates() as times, unchecked_distributions():
            agent.learn(total_timesteps=UPDATES * cfg.ppo.n_steps)
    finally:
        GroupClippedAdam.foreach = given
    return statistics.median(times), [p.detach().clone() for p in agent.policy.parameters()]


def bc_epochs(
    cfg: ExperimentConfig, env_args: tuple, pairs: tuple, foreach: bool
) -> tuple[float, list]:
    """Seconds per epoch of behaviour cloning, and the parameters after ``BC_EPOCHS``."""
    agent = make_ppo(cfg, envs.PretrainEnv(*env_args, seed=0), seed=0)
    plant = env_args[2]
    pc = cfg.pretrain.model_copy(update={"bc_epochs": BC_EPOCHS})
    t0 = time.perf_counter()
    behaviour_clone(
        agent,
        *pairs,
        pc,
        batch_size=cfg.ppo.batch_size,
        seed=0,
        u_lb=plant.u_lb,
        u_ub=plant.u_ub,
        foreach=foreach,
    )
    per_epoch = (time.perf_counter() - t0) / BC_EPOCHS
    return per_epoch, [p.detach().clone() for p in agent.policy.parameters()]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(ROOT / "configs" / "paper.yaml"))
    parser.add_argument("--repeat", type=int, default=3, help="runs of each form (default 3)")
    parser.add_argument(
        "--bc-batches", type=int, default=200, help="informer batches of BC pairs (default 200)"
    )
    args = parser.parse_args()
    for flag, value in (("--repeat", args.repeat), ("--bc-batches", args.bc_batches)):
        if value < 1:
            parser.error(f"{flag} {value}: must be at least 1")
    cfg = load_config(args.config)
    print(f"machine load (1, 5, 15 min) before: {os.getloadavg()} on {os.cpu_count()} cores")
    with torch_threads(1):
        rto = stages.run_rto(cfg).tables
        ltv = stages.run_ltv(cfg, rto).tables
        plant, model, _ = context(cfg, rto, ltv)
        env_args = (cfg, model, plant)
        pairs = collect_informer_pairs(cfg, plant, model, args.bc_batches, seed=0)
        n = len(pairs[0])
        results: dict[str, dict[bool, list[float]]] = {"ppo": {}, "bc": {}}
        params: dict[str, dict[bool, list]] = {"ppo": {}, "bc": {}}
        for rep in range(args.repeat):
            for foreach in (True, False) if rep % 2 == 0 else (False, True):
                for name, run in (
                    ("ppo", lambda fe: ppo_updates(cfg, env_args, fe)),
                    ("bc", lambda fe: bc_epochs(cfg, env_args, pairs, fe)),
                ):
                    seconds, found = run(foreach)
                    results[name].setdefault(foreach, []).append(seconds)
                    params[name].setdefault(foreach, found)
    minibatches = {
        "ppo": cfg.ppo.n_epochs * (cfg.ppo.n_steps // cfg.ppo.batch_size),
        "bc": -(-n // cfg.ppo.batch_size),
    }
    labels = {
        "ppo": f"PPO update ({minibatches['ppo']} minibatches)",
        "bc": f"BC epoch ({n} pairs, {minibatches['bc']} minibatches)",
    }
    for name in ("ppo", "bc"):
        loop = statistics.median(results[name][False])
        fe = statistics.median(results[name][True])
        same = all(
            th.equal(a, b) for a, b in zip(params[name][True], params[name][False], strict=True)
        )
        print(
            f"{labels[name]:44s}: per-tensor loop {loop:.3f} s, foreach {fe:.3f} s"
            f" ({(loop - fe) / minibatches[name] * 1e3:.3f} ms less per minibatch),"
            f" ratio {loop / fe:.2f}x; same parameters bit for bit: {same}"
        )
    print(f"machine load (1, 5, 15 min) after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
