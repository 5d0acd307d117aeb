"""Stages 4-6 on the quick config with tiny step counts."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch as th

from ilcirl_core import agents, envs, rl_stages, stages
from ilcirl_core.config import load_config


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    with agents.torch_threads(1):
        yield


@pytest.fixture(scope="module")
def cfg():
    return load_config(
        "configs/quick.yaml",
        [
            "ppo.n_steps=80",
            "ppo.batch_size=40",
            "pretrain.episodes=3",
            "pretrain.bc_batches=5",
            "pretrain.bc_epochs=60",
            "pretrain.eval_episodes=2",
            "online.episodes=5",
            "online.seeds=[0, 1]",
        ],
    )


@pytest.fixture(scope="module")
def upstream(cfg):
    rto = stages.run_rto(cfg)
    return rto.tables, stages.run_ltv(cfg, rto.tables).tables


@pytest.fixture(scope="module")
def pretrain(cfg, upstream):
    calls = []
    out = rl_stages.run_pretrain(cfg, *upstream, progress=lambda d, t: calls.append((d, t)))
    out.summary["progress_calls"] = calls
    return out


@pytest.fixture(scope="module")
def online(cfg, upstream, pretrain):
    return rl_stages.run_online(cfg, *upstream, pretrain.blobs)


def test_stage_reads_cover_config_sections(cfg):
    fields = set(type(cfg).model_fields)
    for name, reads in rl_stages.RL_STAGE_READS.items():
        assert set(reads) <= fields, name
    assert "pretrain" in rl_stages.RL_STAGE_READS["pretrain"]
    assert "online" in rl_stages.RL_STAGE_READS["online"]


def test_pretrain_compares_ppo_and_bc(cfg, pretrain):
    comp = pretrain.tables["comparison"].set_index("method")
    assert list(comp.index) == ["init", "ppo", "bc"]
    # BC reaches the interior of the flow range: far better than the initial policy
    assert comp.loc["bc", "imitation_mae"] < 0.3
    assert comp.loc["bc", "imitation_mae"] < 0.2 * comp.loc["init", "imitation_mae"]
    assert comp.loc["bc", "samples"] == cfg.pretrain.bc_batches * cfg.time.steps
    assert len(pretrain.tables["ppo_curve"]) == cfg.pretrain.episodes
    assert len(pretrain.tables["bc_curve"]) == cfg.pretrain.bc_epochs
    assert set(pretrain.blobs) == {"agent.zip", "agent_ppo.zip", "agent_bc.zip"}
    assert pretrain.blobs["agent.zip"] == pretrain.blobs["agent_bc.zip"]  # pretrain.method
    assert {"step", "metric", "value"} == set(pretrain.series.columns)
    calls = pretrain.summary["progress_calls"]
    assert calls[-1][0] == calls[-1][1] and all(d <= t for d, t in calls)


def test_bc_agent_deterministic_flow_is_interior(cfg, upstream, pretrain):
    plant = stages.model_plant(cfg)
    model = stages.ltv_from_tables(plant, *upstream)
    bc = agents.load_agent(pretrain.blobs["agent_bc.zip"])
    env = envs.PretrainEnv(cfg, model, plant, seed=123)
    obs, info = env.reset(seed=123)
    flows, targets, trunc = [], [], False
    while not trunc:
        act, _ = bc.predict(obs, deterministic=True)
        obs, _, _, trunc, info = env.step(act)
        flows.append(info["a_raw"])
        targets.append(info["u_ilc"])
    flows = np.asarray(flows)
    assert np.all(flows > 0.0) and flows.max() > 0.8  # not stuck at the 0 L/s bound
    assert np.mean(np.abs(flows - np.asarray(targets))) < 0.3


def test_online_stage_runs_K_episodes_per_seed(cfg, online):
    ep = online.tables["episodes"]
    assert set(ep["seed"]) == {0, 1}
    for _, g in ep.groupby("seed"):
        assert list(g["episode"]) == list(range(1, cfg.online.episodes + 1))
        assert g["theta_mean"].iloc[-1] == 0.0  # k = K: the agent alone (Eq. 44)
        assert g["theta_mean"].iloc[0] > 0.0
    assert np.isfinite(ep[list(envs.EPISODE_METRICS)].to_numpy()).all()
    comp = online.tables["comparison"]
    assert set(comp["window"]) == {"first_1", "first_10", "last_100"}
    assert (comp["n_seeds"] == 2).all()
    assert {"agent.zip", "agent_seed0.zip", "agent_seed1.zip"} == set(online.blobs)


def test_online_stage_reproducible_bit_for_bit(cfg, upstream, pretrain, online):
    again = rl_stages.run_online(cfg, *upstream, pretrain.blobs)
    cols = [c for c in online.tables["episodes"].columns if c != "wall_s"]
    pd.testing.assert_frame_equal(online.tables["episodes"][cols], again.tables["episodes"][cols])
    for name in ("agent_seed0.zip", "agent_seed1.zip"):
        a = agents.policy_state(agents.load_agent(online.blobs[name]))
        b = agents.policy_state(agents.load_agent(again.blobs[name]))
        assert all(th.equal(a[k], b[k]) for k in a)


def test_online_agent_starts_from_pretrained_weights(cfg, pretrain, online):
    pre = agents.policy_state(agents.load_agent(pretrain.blobs["agent.zip"]))
    post = agents.policy_state(agents.load_agent(online.blobs["agent.zip"]))
    assert not th.equal(pre["action_net.weight"], post["action_net.weight"])  # trained
    # the log-std started at online.log_std_init and moved only by PPO updates
    assert abs(float(post["log_std"][0]) - cfg.online.log_std_init) < 0.5


def test_saved_agent_reloads_and_acts_on_plant(cfg, upstream, online):
    plant = stages.model_plant(cfg)
    model = stages.ltv_from_tables(plant, *upstream)
    sim = stages.make_simulator(cfg, stages.true_plant(cfg))
    agent = agents.load_agent(online.blobs["agent.zip"])
    again = agents.load_agent(agents.save_agent(agent))
    res = []
    for m in (agent, again):
        env = envs.OnlineFusionEnv(cfg, model, plant, sim, seed=0, theta_override=0.0)
        obs, _ = env.reset(seed=0)
        acts, trunc = [], False
        while not trunc:
            a, _ = m.predict(obs, deterministic=True)
            obs, _, _, trunc, info = env.step(a)
            acts.append(info["u"])
        res.append(np.asarray(acts))
    np.testing.assert_array_equal(res[0], res[1])
    assert np.all((res[0] >= 0.0) & (res[0] <= 10.0))


def test_baseline_same_realizations_and_comparison(cfg, upstream, online):
    out = rl_stages.run_baseline(cfg, *upstream, online_tables=online.tables)
    ep = out.tables["episodes"]
    assert set(ep["method"]) == {"ilcirl", "ppo", "informer"}
    counts = ep.groupby(["method", "seed"]).size()
    assert (counts == cfg.online.episodes).all()
    assert (ep.loc[ep["method"] == "ppo", "theta_mean"] == 0.0).all()
    assert (ep.loc[ep["method"] == "informer", "theta_mean"] == 1.0).all()
    comp = out.tables["comparison"]
    assert set(comp["method"]) == {"ilcirl", "ppo", "informer"}
    # the informer alone is replayed on exactly the stage-5/6 realizations
    plant = stages.model_plant(cfg)
    model = stages.ltv_from_tables(plant, *upstream)
    sim = stages.make_simulator(cfg, stages.true_plant(cfg))
    rows = rl_stages.run_informer_alone(cfg, plant, model, sim, seed=1, episodes=2)
    ref = ep[(ep["method"] == "informer") & (ep["seed"] == 1)].head(2)
    np.testing.assert_array_equal(ref["mse_T"].to_numpy(), [r["mse_T"] for r in rows])


def test_window_stats_hand_computed():
    eps = pd.DataFrame(
        {
            "method": "m",
            "seed": np.repeat([0, 1], 12),
            "episode": np.tile(np.arange(1, 13), 2),
            "mse_T": np.concatenate([np.arange(12.0), 2 * np.arange(12.0)]),
        }
    )
    comp = rl_stages.window_stats(eps, ["method"]).set_index("window")
    # first_1: seeds give 0 and 0; first_10: 4.5 and 9; last_100 (all 12): 5.5 and 11
    assert comp.loc["first_1", "mean"] == 0.0
    assert comp.loc["first_10", "mean"] == pytest.approx(6.75)
    assert comp.loc["first_10", "std"] == pytest.approx(2.25)
    assert comp.loc["last_100", "mean"] == pytest.approx(8.25)
    assert (comp["n_seeds"] == 2).all()
