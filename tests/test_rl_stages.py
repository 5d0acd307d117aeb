"""Stages 4-6 on the quick config with tiny step counts."""

from __future__ import annotations

import copy

import numpy as np
import pandas as pd
import pytest
import torch as th

from ilcirl_core import metrics, stages
from ilcirl_core.config import load_config
from ilcirl_core.rl import agent_io, envs, evaluation, ppo, threads
from ilcirl_core.stages import online as online_stage
from ilcirl_core.stages import studies


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    with threads.torch_threads(1):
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
    out = stages.run_pretrain(cfg, *upstream, progress=lambda d, t: calls.append((d, t)))
    out.summary["progress_calls"] = calls
    return out


@pytest.fixture(scope="module")
def online(cfg, upstream, pretrain):
    return stages.run_online(cfg, *upstream, pretrain.blobs, pretrain=pretrain.tables)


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
    bc = agent_io.load_agent(pretrain.blobs["agent_bc.zip"])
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
    assert np.isfinite(ep[list(online_stage.COMPARISON_METRICS)].to_numpy()).all()
    comp = online.tables["comparison"]
    assert set(comp["window"]) == {"first_1", "first_10", "last_100"}
    assert (comp["n_seeds"] == 2).all()
    stored = {"agent.zip", "agent_seed0.zip", "agent_seed1.zip"}
    assert stored | {"agent_last_seed0.zip", "agent_last_seed1.zip"} == set(online.blobs)
    assert online.metrics["ilcirl_fallbacks_total"] == ep["fallbacks"].sum()  # QP events


def test_online_reproducible_and_unaffected_by_evaluation(cfg, upstream, pretrain, online):
    """A rerun with an evaluation after *every* training episode trains bit for bit alike.

    Only seed 1 is rerun: each seed's run is seeded on its own (``make_ppo`` reseeds).
    """
    assert cfg.online.eval_every == 3  # the fixture evaluates at 0, 3, 5 only
    dense = studies.with_online(cfg, eval_every=1, seeds=(1,))
    again = stages.run_online(dense, *upstream, pretrain.blobs, pretrain=pretrain.tables)
    ep = online.tables["episodes"]
    cols = [c for c in ep.columns if c != "wall_s"]
    pd.testing.assert_frame_equal(
        ep.loc[ep["seed"] == 1, cols].reset_index(drop=True), again.tables["episodes"][cols]
    )
    a = agent_io.policy_state(agent_io.load_agent(online.blobs["agent_seed1.zip"]))
    b = agent_io.policy_state(agent_io.load_agent(again.blobs["agent_seed1.zip"]))
    assert all(th.equal(a[k], b[k]) for k in a)
    ev_sparse = online.tables["evaluation"]
    ev_sparse = ev_sparse[ev_sparse["seed"] == 1]
    ev_dense = again.tables["evaluation"]
    assert sorted(set(ev_dense["train_episode"])) == [0, 1, 2, 3, 4, 5]
    common = ev_dense[ev_dense["train_episode"].isin([0, 3, 5])].reset_index(drop=True)
    pd.testing.assert_frame_equal(ev_sparse.reset_index(drop=True), common)


def test_online_evaluation_table_and_series(cfg, online):
    ev = online.tables["evaluation"]
    K, n = cfg.online.episodes, cfg.online.eval_episodes
    assert evaluation.eval_points(K, cfg.online.eval_every) == [0, 3, 5]
    assert len(ev) == 2 * 3 * len(evaluation.EVAL_MODES)  # seeds x points x modes
    assert (ev["eval_episodes"] == n).all()
    assert set(ev["mode"]) == set(evaluation.EVAL_MODES)
    raw = online.tables["evaluation_episodes"]
    assert len(raw) == len(ev) * n
    assert np.isfinite(ev[[*evaluation.EVAL_METRICS, "fallbacks_sum"]].to_numpy()).all()
    for _, g in ev.groupby("seed"):
        m = {(r.train_episode, r.mode): r for r in g.itertuples()}
        assert m[(0, "agent_alone")].theta_mean == 0.0
        assert m[(0, "informer_alone")].theta_mean == 1.0
        assert 0.0 < m[(0, "fused")].theta_mean < 1.0  # k = 0: the schedule factor is 1
        # after k = K the fusion gives the agent full authority: fused is the agent alone
        assert m[(K, "fused")].theta_mean == 0.0
        assert m[(K, "fused")].mse_tracked == m[(K, "agent_alone")].mse_tracked
        # the informer alone does not depend on the agent: the same at every point
        inf = g[g["mode"] == "informer_alone"]
        assert inf["mse_tracked"].nunique() == 1 and inf["fallbacks_sum"].nunique() == 1
        # the agent changed between the first and the last evaluation
        assert m[(0, "agent_alone")].mse_tracked != m[(K, "agent_alone")].mse_tracked
    # held-out: the evaluation realizations are not the training ones
    ep = online.tables["episodes"]
    first_train = ep[(ep["seed"] == 0) & (ep["episode"] == 1)]["mse_tracked"].iloc[0]
    first_eval = raw[(raw["seed"] == 0) & (raw["mode"] == "informer_alone")]["mse_tracked"].iloc[0]
    assert first_eval != first_train
    ser = online.series
    for mode in evaluation.EVAL_MODES:
        for metric in evaluation.EVAL_SERIES_METRICS:
            sub = ser[ser["metric"] == f"eval/ilcirl/{mode}/seed1/{metric}"]
            assert list(sub["step"]) == [0, 3, 5], (mode, metric)
    assert "ilcirl_eval_agent_alone_mse_tracked_end" in online.metrics
    assert online.metrics["ilcirl_eval_agent_alone_mse_tracked_end"] == pytest.approx(
        ev.loc[(ev["mode"] == "agent_alone") & (ev["train_episode"] == K), "mse_tracked"].mean()
    )


def test_evaluation_leaves_agent_and_training_env_untouched(cfg, upstream, pretrain):
    plant = stages.model_plant(cfg)
    model = stages.ltv_from_tables(plant, *upstream)
    sim = stages.make_simulator(cfg, stages.true_plant(cfg))
    env = envs.OnlineFusionEnv(cfg, model, plant, sim, seed=4, K=5)
    agent = ppo.make_ppo(cfg, env, 4, log_std_init=-1.0)
    agent.policy.load_state_dict(
        agent_io.load_agent(pretrain.blobs["agent.zip"]).policy.state_dict()
    )
    agent.learn(cfg.ppo.n_steps)  # one rollout and one PPO update: Adam moments exist
    pol = agent_io.policy_state(agent)
    opt = copy.deepcopy(agent.policy.optimizer.state_dict())
    counters = (agent.num_timesteps, agent._n_updates, env.episode, env._t, env.informer.batch)
    x_hat = env.informer.x_hat.copy()
    rng_state = copy.deepcopy(env.dist.rng.bit_generator.state)
    torch_rng = th.get_rng_state().clone()
    last_obs = agent._last_obs.copy()
    ev = evaluation.TrainingEvaluator(cfg, plant, model, sim, agent, method="m", seed=4, K=5)
    ev(0)
    ev(3)
    assert len(ev.rows) == 2 * len(evaluation.EVAL_MODES) * cfg.online.eval_episodes
    after = agent_io.policy_state(agent)
    assert all(th.equal(pol[k], after[k]) for k in pol)
    opt_after = agent.policy.optimizer.state_dict()
    for pid, st in opt["state"].items():
        for key, val in st.items():
            assert th.equal(val, opt_after["state"][pid][key])
    assert counters == (
        agent.num_timesteps,
        agent._n_updates,
        env.episode,
        env._t,
        env.informer.batch,
    )
    np.testing.assert_array_equal(x_hat, env.informer.x_hat)
    assert env.dist.rng.bit_generator.state == rng_state
    assert th.equal(torch_rng, th.get_rng_state())  # deterministic actions: no sampling
    np.testing.assert_array_equal(last_obs, agent._last_obs)


def test_online_agent_starts_from_pretrained_weights(cfg, upstream, pretrain, online):
    # the evaluation before the first online episode is the pretrained agent's own
    plant, model, sim = stages.context(cfg, *upstream)
    bc = agent_io.load_agent(pretrain.blobs["agent.zip"])
    rows = evaluation.evaluate_modes(
        cfg, plant, model, sim, bc, seed=0, episodes=cfg.online.eval_episodes,
        modes=("agent_alone",), K=cfg.online.episodes,
    )  # fmt: skip
    ev = online.tables["evaluation_episodes"]
    at0 = ev[(ev["seed"] == 0) & (ev["train_episode"] == 0) & (ev["mode"] == "agent_alone")]
    np.testing.assert_array_equal(at0["mse_tracked"], [r["mse_tracked"] for r in rows])
    fresh = ppo.make_ppo(cfg, envs.OnlineFusionEnv(cfg, model, plant, sim, seed=0), 0)
    rows_fresh = evaluation.evaluate_modes(
        cfg, plant, model, sim, fresh, seed=0, episodes=1, modes=("agent_alone",)
    )
    assert rows_fresh[0]["mse_tracked"] != rows[0]["mse_tracked"]  # the check can tell
    pre = agent_io.policy_state(bc)
    post = agent_io.policy_state(agent_io.load_agent(online.blobs["agent_last_seed0.zip"]))
    assert not th.equal(pre["action_net.weight"], post["action_net.weight"])  # trained
    # the log-std was frozen on its schedule: log_std_init at the start, log_std_final at K
    assert float(pre["log_std"][0]) != cfg.online.log_std_init  # BC left it at PPO's init
    assert float(post["log_std"][0]) == pytest.approx(cfg.online.log_std_final)


def test_saved_agent_reloads_and_acts_on_plant(cfg, upstream, online):
    plant = stages.model_plant(cfg)
    model = stages.ltv_from_tables(plant, *upstream)
    sim = stages.make_simulator(cfg, stages.true_plant(cfg))
    agent = agent_io.load_agent(online.blobs["agent.zip"])
    again = agent_io.load_agent(agent_io.save_agent(agent))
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
    from ilcirl_core.stages import run_compare

    out = stages.run_baseline(cfg, *upstream)
    assert set(out.tables["episodes"]["method"]) == {"ppo", "informer"}
    both = run_compare(online.tables, out.tables)  # the compare stage merges stages 5 and 6
    ep = both.tables["episodes"]
    assert set(ep["method"]) == {"ilcirl", "ppo", "informer"}
    counts = ep.groupby(["method", "seed"]).size()
    assert (counts == cfg.online.episodes).all()
    assert (ep.loc[ep["method"] == "ppo", "theta_mean"] == 0.0).all()
    assert (ep.loc[ep["method"] == "informer", "theta_mean"] == 1.0).all()
    comp = both.tables["comparison"]
    assert set(comp["method"]) == {"ilcirl", "ppo", "informer"}
    # the informer alone is replayed on exactly the stage-5/6 realizations
    plant = stages.model_plant(cfg)
    model = stages.ltv_from_tables(plant, *upstream)
    sim = stages.make_simulator(cfg, stages.true_plant(cfg))
    rows = online_stage.run_informer_alone(cfg, plant, model, sim, seed=1, episodes=2)
    ref = ep[(ep["method"] == "informer") & (ep["seed"] == 1)].head(2)
    np.testing.assert_array_equal(ref["mse_tracked"].to_numpy(), rows["mse_tracked"].to_numpy())
    # evaluation: plain PPO alone and the informer reference, at the same points and on
    # the same held-out realizations as IL-CIRL's evaluation
    ev = both.tables["evaluation"]
    assert set(ev["method"]) == {"ilcirl", "ppo"}
    assert set(ev.loc[ev["method"] == "ppo", "mode"]) == {"agent_alone", "informer_alone"}
    assert sorted(set(ev.loc[ev["method"] == "ppo", "train_episode"])) == [0, 3, 5]
    key = ["seed", "train_episode"]
    inf_ppo = ev[(ev["method"] == "ppo") & (ev["mode"] == "informer_alone")].set_index(key)
    inf_il = ev[(ev["method"] == "ilcirl") & (ev["mode"] == "informer_alone")].set_index(key)
    cols = ["mse_tracked", "product_final", "econ_cost", "fallbacks_sum"]
    pd.testing.assert_frame_equal(inf_ppo[cols], inf_il.loc[inf_ppo.index, cols])
    assert any(m.startswith("eval/ppo/agent_alone/seed0/") for m in out.series["metric"])


def test_exploration_study_runs_stage5_per_value(cfg, upstream, pretrain, online):
    one = studies.with_online(cfg, seeds=(0,))
    values = [cfg.online.log_std_init, 0.5]
    out = stages.run_exploration_study(
        one, *upstream, pretrain.blobs, values, pretrain=pretrain.tables
    )
    study = out.tables["study"].set_index("log_std_init")
    assert list(study.index) == values and (study["n_seeds"] == 1).all()
    for c in (
        "train_mse_tracked_first_10",
        "train_mse_tracked_last_100",
        "eval_agent_alone_mse_tracked_end",
        "eval_informer_alone_mse_tracked_end",
        "train_fallbacks_sum",
        "eval_agent_alone_fallbacks_sum_end",
    ):
        assert np.isfinite(study[c]).all(), c
    # the value equal to the config's is exactly stage 5 with that config (same seed)
    ep = out.tables["episodes"]
    mine = ep[ep["log_std_init"] == cfg.online.log_std_init].drop(columns="log_std_init")
    ref = online.tables["episodes"]
    ref = ref[ref["seed"] == 0]
    cols = [c for c in ref.columns if c != "wall_s"]
    pd.testing.assert_frame_equal(
        mine[cols].reset_index(drop=True), ref[cols].reset_index(drop=True)
    )
    # the spread reaches the plant: a wider policy imitates worse in training
    im = ep.groupby("log_std_init")["imitation_mean"].mean()
    assert im[0.5] > 2 * im[cfg.online.log_std_init]
    # the informer alone is the same reference for every value
    assert study["eval_informer_alone_mse_tracked_end"].nunique() == 1
    assert set(out.blobs) == {f"agent_logstd{v:g}_seed0.zip" for v in values}
    assert out.tables["study_seeds"].shape[0] == len(values)


def test_compare_agent_vs_informer_on_held_out_batches(cfg, upstream, online):
    df = stages.compare_agent_vs_informer(cfg, *upstream, online.blobs["agent.zip"], 2, [0, 1])
    assert len(df) == 2 * 2 * 2  # seeds x modes x episodes
    assert set(df["mode"]) == {"agent_alone", "informer_alone"}
    assert (df.loc[df["mode"] == "agent_alone", "theta_mean"] == 0.0).all()
    # the test stream is held out from the training-time evaluation stream
    ev = online.tables["evaluation_episodes"]
    inf_eval = ev[(ev["seed"] == 0) & (ev["mode"] == "informer_alone")]["mse_tracked"].iloc[0]
    inf_test = df[(df["seed"] == 0) & (df["mode"] == "informer_alone")]["mse_tracked"].iloc[0]
    assert inf_eval != inf_test
    # model mismatch changes the true plant only: same agent, same realizations, other result
    mis = load_config("configs/quick.yaml", ["disturbance.plant_overrides.kinetics_scale=1.05"])
    df2 = stages.compare_agent_vs_informer(mis, *upstream, online.blobs["agent.zip"], 1, [0])
    a = df[(df["seed"] == 0) & (df["eval_episode"] == 1)].set_index("mode")
    b = df2.set_index("mode")
    assert b.loc["informer_alone", "product_final"] != a.loc["informer_alone", "product_final"]
    assert b.loc["agent_alone", "mse_tracked"] != a.loc["agent_alone", "mse_tracked"]


def test_window_stats_hand_computed():
    eps = pd.DataFrame(
        {
            "method": "m",
            "seed": np.repeat([0, 1], 12),
            "episode": np.tile(np.arange(1, 13), 2),
            "mse_tracked": np.concatenate([np.arange(12.0), 2 * np.arange(12.0)]),
        }
    )
    comp = metrics.window_stats(eps, ["method"], ["mse_tracked"]).set_index("window")
    # first_1: seeds give 0 and 0; first_10: 4.5 and 9; last_100 (all 12): 5.5 and 11
    assert comp.loc["first_1", "mean"] == 0.0
    assert comp.loc["first_10", "mean"] == pytest.approx(6.75)
    assert comp.loc["first_10", "std"] == pytest.approx(2.25)
    assert comp.loc["last_100", "mean"] == pytest.approx(8.25)
    assert (comp["n_seeds"] == 2).all()
    # the episodes each window held: 12 episodes cannot fill the last 100
    assert comp["episodes"].to_dict() == {"first_1": 1, "first_10": 10, "last_100": 12}
    short = metrics.window_stats(eps[eps["episode"] <= 6], ["method"], ["mse_tracked"])
    assert short.set_index("window")["episodes"].to_dict() == {
        "first_1": 1,
        "first_10": 6,
        "last_100": 6,
    }


def test_ppo_diagnostics_are_kept_per_update(cfg, online):
    diag = online.tables["diagnostics"]
    for _, g in diag.groupby("seed"):
        # one row per PPO update: K episodes of N steps in rollouts of n_steps
        n_rollouts = -(-cfg.online.episodes * cfg.time.steps // cfg.ppo.n_steps)
        assert list(g["update"]) == list(range(1, len(g) + 1))
        assert n_rollouts - 1 <= len(g) <= n_rollouts
        # the actor's rate is annealed from ppo.actor_lr to online.actor_lr_final of it
        lr = g["learning_rate_actor"].to_numpy()
        f = cfg.online.actor_lr_final
        assert (np.diff(lr) < 0).all() and (lr <= cfg.ppo.actor_lr).all()
        assert lr[-1] == pytest.approx(f * cfg.ppo.actor_lr)
        assert (g["learning_rate_critic"] == cfg.ppo.critic_lr).all()
    cols = ["value_loss", "policy_gradient_loss", "approx_kl", "clip_fraction"]
    assert np.isfinite(diag[[*cols, "explained_variance"]].to_numpy()).all()
    assert (diag["value_loss"] > 0).all()
    ser = online.series
    sub = ser[ser["metric"] == "ppo/ilcirl/seed0/approx_kl"]
    assert len(sub) == (diag["seed"] == 0).sum() and np.isfinite(sub["value"]).all()


def test_continuation_takes_over_the_training_stream(cfg, upstream):
    plant, model, sim = stages.context(cfg, *upstream)
    train = envs.OnlineFusionEnv(cfg, model, plant, sim, seed=3, K=4)
    policy = lambda o: np.array([-0.85], np.float32)  # noqa: E731
    for i in range(2):
        envs.run_episode(train, policy, seed=3 if i == 0 else None)
    before = copy.deepcopy(train.dist.rng.bit_generator.state)
    cont = envs.OnlineFusionEnv(cfg, model, plant, sim, seed=3, theta_override=1.0)
    cont.continue_from(train)
    assert train.dist.rng.bit_generator.state == before  # the training env is untouched
    cont.reset()
    # batch 3 of the same disturbance sequence, with the noise batch 3 would have had
    from ilcirl_core.disturbances import DisturbanceProcess

    replay = DisturbanceProcess(
        cfg.disturbance, model.N, np.random.default_rng([3, envs.ONLINE_STREAM]), nd=plant.nd
    )
    for _ in range(2):
        replay.next_batch()
    np.testing.assert_array_equal(cont.d, replay.next_batch())
    assert cont.episode == 3
    ref = np.random.default_rng([3, envs.ONLINE_STREAM, 1, 3]).bit_generator.state
    assert cont.noise_rng.bit_generator.state == ref
    # the filter starts from the posterior training left
    np.testing.assert_array_equal(cont.informer.x_hat, train.informer.x_post)
    # a fresh deployment (fresh informer, fresh stream) starts elsewhere
    fresh = envs.OnlineFusionEnv(cfg, model, plant, sim, seed=3, theta_override=1.0)
    fresh.reset(seed=3)
    assert not np.array_equal(fresh.d, cont.d)
    # SB3 resets the next batch as soon as one ends: that batch is taken over, not skipped
    train.reset()
    cont2 = envs.OnlineFusionEnv(cfg, model, plant, sim, seed=3, theta_override=1.0)
    cont2.continue_from(train)
    cont2.reset()
    np.testing.assert_array_equal(cont2.d, cont.d)
    assert cont2.episode == 3
    np.testing.assert_array_equal(cont2.informer.x_hat, train.informer.x_post)


def test_online_continuation_table(cfg, online):
    cont = online.tables["continuation"]
    n = cfg.online.continuation_episodes
    for _, g in cont.groupby(["method", "seed"]):
        modes = set(g["mode"])
        assert {"agent_alone", "informer_alone"} <= modes
        for _, gm in g.groupby("mode"):
            assert list(gm["eval_episode"]) == list(range(1, n + 1))
    assert np.isfinite(cont[list(evaluation.EVAL_METRICS)].to_numpy()).all()
    assert "ilcirl_continuation_agent_alone_mse_tracked" in online.metrics
    inf = cont[cont["mode"] == "informer_alone"]
    assert (inf["theta_mean"] == 1.0).all()


def test_promotion_gate_never_stores_an_agent_worse_than_the_pretrained_one(
    cfg, upstream, pretrain
):
    """Sabotaged training (a huge actor step every update): the gate keeps the pretrained
    agent, whose held-out evaluation it reproduces, while the last agent is worse."""
    bad = studies.with_online(cfg, seeds=(0,), episodes=6, eval_every=2)
    data = bad.model_dump(mode="json")
    data["ppo"] |= {"actor_lr": 0.5, "n_epochs": 20}
    bad = type(cfg).model_validate(data)
    out = stages.run_online(bad, *upstream, pretrain.blobs, pretrain=pretrain.tables)
    prom = out.tables["promotion"].iloc[0]
    ev = out.tables["evaluation"]
    alone = ev[ev["mode"] == "agent_alone"].set_index("train_episode")["mse_tracked"]
    # the stored agent is the best evaluation point, at least as good as the pretrained one
    assert alone.loc[prom["episode"]] == alone.min() <= alone.loc[0]
    assert alone.loc[bad.online.episodes] > alone.loc[0]  # the sabotage did harm
    assert "best agent-alone evaluation" in prom["reason"]
    # the stored blob is that agent: re-evaluated, it gives the same numbers
    plant, model, sim = stages.context(bad, *upstream)
    rows = evaluation.evaluate_modes(
        bad, plant, model, sim, agent_io.load_agent(out.blobs["agent.zip"]), seed=0,
        episodes=bad.online.eval_episodes, modes=("agent_alone",), K=bad.online.episodes,
    )  # fmt: skip
    assert np.mean([r["mse_tracked"] for r in rows]) == pytest.approx(alone.loc[prom["episode"]])
    assert out.blobs["agent.zip"] != out.blobs["agent_last_seed0.zip"]
    # promotion off: the last agent is stored
    last = type(cfg).model_validate({**data, "online": {**data["online"], "promotion": "last"}})
    out_last = stages.run_online(last, *upstream, pretrain.blobs, pretrain=pretrain.tables)
    assert out_last.tables["promotion"].iloc[0]["episode"] == bad.online.episodes
    assert out_last.blobs["agent.zip"] == out_last.blobs["agent_last_seed0.zip"]


def test_seeds_in_separate_processes_give_the_same_stage(cfg, upstream, pretrain, online):
    """Stage 5 with its two seeds in two processes: the same tables and agents, bit for bit.

    The upstream tables come as read-only mapping views, as the pipeline passes them."""
    from types import MappingProxyType

    rto, ltv = (MappingProxyType(dict(t)) for t in upstream)
    par = stages.run_online(cfg, rto, ltv, pretrain.blobs, workers=2, pretrain=pretrain.tables)
    assert par.blobs == online.blobs
    for name, table in online.tables.items():
        cols = [c for c in table.columns if c != "wall_s"]
        pd.testing.assert_frame_equal(par.tables[name][cols], table[cols], obj=name)
