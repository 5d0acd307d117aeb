"""Environments and controllers on the real informer (quick config)."""

from __future__ import annotations

import math
import warnings
from types import SimpleNamespace

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_checker import check_env

from ilcirl_core import stages
from ilcirl_core.batch_filter import LiftedBatchFilter
from ilcirl_core.config import load_config
from ilcirl_core.deploy import FusedController, LeanController
from ilcirl_core.disturbances import DisturbanceProcess, measure_lab, measure_online
from ilcirl_core.ilc import HierarchicalILC
from ilcirl_core.rl import envs, ppo, rewards, spaces, threads
from ilcirl_core.rl.evaluation import evaluate_modes


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    with threads.torch_threads(1):
        yield


@pytest.fixture(scope="module")
def ctx():
    cfg = load_config("configs/quick.yaml", ["ppo.n_steps=80", "ppo.batch_size=40"])
    rto = stages.run_rto(cfg)
    ltv = stages.run_ltv(cfg, rto.tables)
    plant = stages.model_plant(cfg)
    model = stages.ltv_from_tables(plant, rto.tables, ltv.tables)
    sim = stages.make_simulator(cfg, stages.true_plant(cfg))
    return SimpleNamespace(cfg=cfg, plant=plant, model=model, sim=sim)


def make(ctx, kind: str, **kw):
    if kind == "pretrain":
        return envs.PretrainEnv(ctx.cfg, ctx.model, ctx.plant, **kw)
    if kind == "fusion":
        return envs.OnlineFusionEnv(ctx.cfg, ctx.model, ctx.plant, ctx.sim, **kw)
    return envs.PlantEnv(ctx.cfg, ctx.model, ctx.plant, ctx.sim, **kw)


@pytest.fixture(scope="module")
def agent(ctx):
    """A briefly trained agent whose deterministic flow is in the interior of the range."""
    env = make(ctx, "fusion", seed=0)
    m = ppo.make_ppo(ctx.cfg, env, seed=0, log_std_init=-1.0)
    with th.no_grad():
        m.policy.action_net.bias.fill_(-0.85)  # about 0.75 L/s, near the nominal flow
    m.learn(80)
    return m


def _s(v) -> float:
    """The one value of a 1-input array."""
    return float(np.ravel(v)[0])


def _trajectory(env):
    """True states ``x(0..N)`` and applied inputs of the env's current episode."""
    tr = env.episode_trajectory()
    X = np.stack([tr[n] for n in env.model_plant.state_names], axis=1)
    U = np.stack([tr[f"u_{n}"][:-1] for n in env.model_plant.input_names], axis=1)
    return X, U


@pytest.mark.parametrize("kind", ["pretrain", "fusion", "plant"])
def test_check_env(ctx, kind):
    env = make(ctx, kind)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, warn=True, skip_render_check=True)
    # the only warning is the intended one: the box is wider than [-1, 1] on purpose
    other = [str(w.message) for w in caught if "symmetric and normalized Box" not in str(w.message)]
    assert other == []


@pytest.mark.parametrize("kind", ["pretrain", "fusion", "plant"])
def test_episode_is_one_truncated_batch(ctx, kind):
    env = make(ctx, kind, seed=1)
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    np.testing.assert_allclose(obs[:4], env.scaler(ctx.model.x_nom[0], 0))
    steps, trunc, term = 0, False, False
    while not (trunc or term):
        obs, r, term, trunc, info = env.step(np.array([-0.8], np.float32))
        steps += 1
        assert np.isfinite(r) and env.observation_space.contains(obs)
        assert {"u_ilc", "a", "a_raw", "theta", "u"} <= set(info)
        assert all(np.shape(info[k]) == (1,) for k in ("u_ilc", "a", "a_raw", "theta", "u"))
    assert (steps, term, trunc) == (ctx.model.N, False, True)
    m = info["episode_metrics"]
    expected = {"mse_tracked", "mse_state", "product_final", "econ_cost", "violations"}
    assert expected | {"theta_mean", "imitation_mean", "return", "fallbacks"} <= set(m)
    X, U = _trajectory(env)
    assert m["econ_cost"] == pytest.approx(ctx.plant.objective.value(X[-1], U))  # Eq. 57
    assert m["product_final"] == X[-1, ctx.plant.i_product]
    i = ctx.plant.i_tracked
    assert m["mse_tracked"] == pytest.approx(np.mean((X[1:, i] - ctx.model.x_nom[1:, i]) ** 2))
    assert env.episode_log[-1] == m
    with pytest.raises(RuntimeError, match="batch is over"):
        env.step(np.array([0.0], np.float32))


def test_pretrain_plant_is_lifted_ltv_driven_by_informer(ctx):
    env = make(ctx, "pretrain", seed=2)
    env.reset(seed=2)
    for _ in range(2):  # the second batch: the informer has learned from the first
        rewards, trunc = [], False
        while not trunc:
            raw = np.array([2.5], np.float32)  # far from the informer: only the reward sees it
            _, r, _, trunc, info = env.step(raw)
            np.testing.assert_array_equal(info["u"], info["u_ilc"])
            a_raw = _s(spaces.input_from_raw(2.5, 0.0, 10.0))
            assert r == pytest.approx(-abs(a_raw - _s(info["u_ilc"])))  # Eq. 58
            rewards.append(r)
        X, U = _trajectory(env)
        du = U - ctx.model.u_nom
        pred = ctx.model.x_nom[1:] + ctx.model.predict(du, env.d)  # nominal + Ψ_u δu + Ψ_d d
        np.testing.assert_allclose(X[1:], pred, rtol=0, atol=1e-9)
        env.reset()
    assert env.informer is not None and env.informer.batch == 2


def test_fusion_theta_and_applied_input_bounds(ctx):
    K = 3
    no_shield = ctx.cfg.model_copy(
        update={"online": ctx.cfg.online.model_copy(update={"shield": False})}
    )
    env = envs.OnlineFusionEnv(no_shield, ctx.model, ctx.plant, ctx.sim, seed=3, K=K)
    rng = np.random.default_rng(0)
    env.reset(seed=3)
    us = []
    for k in range(1, K + 2):
        trunc = False
        while not trunc:
            raw = np.array([rng.choice([-3.0, 3.0, rng.uniform(-3, 3)])], np.float32)
            *_, trunc, info = env.step(raw)
            assert env.episode == k
            a, u_ilc, theta = _s(info["a"]), _s(info["u_ilc"]), _s(info["theta"])
            expected = 1.0 - math.exp(-1.1 * abs(a - u_ilc))  # Eq. 44, by hand
            assert theta == pytest.approx(expected * max(0.0, (K - k) / K), abs=1e-15)
            u = theta * u_ilc + (1 - theta) * a  # Eq. 43
            assert _s(info["u"]) == pytest.approx(min(10.0, max(0.0, u)))
            assert a == min(10.0, max(0.0, _s(info["a_raw"])))
            us.append(_s(info["u"]))
        env.reset()
    us = np.asarray(us)
    assert us.min() >= 0.0 and us.max() <= 10.0
    assert np.any(us == 0.0) and np.any(us == 10.0)  # the bounds were actually reached


def test_plant_env_agent_acts_alone_within_bounds(ctx):
    env = make(ctx, "plant", seed=4)
    env.reset(seed=4)
    trunc = False
    while not trunc:
        *_, trunc, info = env.step(np.array([-3.0], np.float32))
        assert _s(info["u"]) == 0.0 and _s(info["theta"]) == 0.0
    _, U = _trajectory(env)
    assert np.all(U == 0.0)
    assert info["episode_metrics"]["theta_mean"] == 0.0


def test_same_seed_same_realizations_for_stage5_and_stage6(ctx):
    fus, pla = make(ctx, "fusion", seed=7), make(ctx, "plant", seed=7)
    for env in (fus, pla):
        env.reset(seed=7)
    for _ in range(2):
        np.testing.assert_array_equal(fus.d, pla.d)
        assert fus.noise_rng.bit_generator.state == pla.noise_rng.bit_generator.state
        for env in (fus, pla):
            trunc = False
            while not trunc:
                *_, trunc, _ = env.step(np.array([0.5], np.float32))
            env.reset()
    first7, other = make(ctx, "fusion"), make(ctx, "fusion")
    first7.reset(seed=7)
    other.reset(seed=8)
    assert not np.array_equal(other.d, first7.d)


def test_seeded_reset_restarts_the_sequence(ctx):
    policy = lambda o: np.array([-0.9])  # noqa: E731
    env = make(ctx, "fusion", seed=0)
    m1 = envs.run_episode(env, policy, seed=11)
    d1 = env.d.copy()
    m1b = envs.run_episode(env, policy)  # episode 2 continues the sequence
    assert m1b["episode"] == 2 and not np.array_equal(env.d, d1)
    m1c = envs.run_episode(env, policy, seed=11)  # a seeded reset restarts it
    assert m1c == m1
    np.testing.assert_array_equal(env.d, d1)
    env2 = make(ctx, "fusion", seed=11)  # the constructor seed serves the first reset
    assert envs.run_episode(env2, policy) == m1


def _manual_batch(ctx, controller, d, noise_rng):
    """Drive the true plant with ``controller`` as the env does (same draws)."""
    x = ctx.sim.plant.x0.copy()
    us, z = [], None
    controller.start_batch()
    for t in range(ctx.model.N):
        u = controller.action(t, z)
        us.append(float(u[0]))
        x = ctx.sim.step(x, u, d[t])
        z = measure_online(x, ctx.plant, ctx.cfg.disturbance, noise_rng)
    y = measure_lab(x, ctx.plant, ctx.cfg.disturbance, noise_rng)
    controller.end_batch(z, y)
    return np.asarray(us)


def _informer(ctx):
    return HierarchicalILC(ctx.model, ctx.plant, ctx.cfg.ilc, ctx.cfg.disturbance)


def test_theta_one_fused_controller_is_the_informer(ctx, agent):
    seed = 21
    dist = DisturbanceProcess(ctx.cfg.disturbance, ctx.model.N, np.random.default_rng(seed))
    batches = [dist.next_batch() for _ in range(2)]
    alone, fused_inf = _informer(ctx), _informer(ctx)
    scaler = spaces.make_scaler(ctx.cfg, ctx.plant)
    fused = FusedController(agent, fused_inf, scaler, ctx.plant, k=1, K=5, theta_override=1.0)
    for i, d in enumerate(batches):
        u_ref = _manual_batch(ctx, alone, d, np.random.default_rng([seed, i]))
        u_fus = _manual_batch(ctx, fused, d, np.random.default_rng([seed, i]))
        np.testing.assert_array_equal(u_fus, u_ref)
        np.testing.assert_array_equal(fused_inf.x_post, alone.x_post)


def test_fused_controller_equals_training_fusion(ctx, agent):
    seed, K = 5, 4
    env = make(ctx, "fusion", seed=seed, K=K)
    obs, _ = env.reset(seed=seed)
    u_env, thetas, trunc = [], [], False
    while not trunc:
        act, _ = agent.predict(obs, deterministic=True)
        obs, _, _, trunc, info = env.step(act)
        u_env.append(info["u"])
        thetas.append(info["theta"])
    assert 0.0 < np.mean(thetas) < 1.0  # a real mixture of agent and informer
    scaler = spaces.make_scaler(ctx.cfg, ctx.plant)
    ctrl = FusedController(agent, _informer(ctx), scaler, ctx.plant, k=1, K=K, theta_gain=1.1)
    dist = DisturbanceProcess(
        ctx.cfg.disturbance, ctx.model.N, np.random.default_rng([seed, envs.ONLINE_STREAM])
    )
    noise = np.random.default_rng([seed, envs.ONLINE_STREAM, 1, 1])
    u_ctrl = _manual_batch(ctx, ctrl, dist.next_batch(), noise)
    np.testing.assert_allclose(u_ctrl, np.ravel(u_env), rtol=0, atol=1e-12)
    assert len(set(np.round(u_ctrl, 6))) > 5  # a non-trivial input sequence


def test_lean_filter_equals_informer_filter(ctx):
    seed = 31
    dist = DisturbanceProcess(ctx.cfg.disturbance, ctx.model.N, np.random.default_rng(seed))
    inf = _informer(ctx)
    kf = LiftedBatchFilter(ctx.model, ctx.plant, ctx.cfg.ilc, ctx.cfg.disturbance)
    rng = np.random.default_rng(seed + 1)
    for _ in range(2):
        d = dist.next_batch()
        inf.start_batch()
        kf.start_batch()
        x, z = ctx.sim.plant.x0.copy(), None
        for t in range(ctx.model.N):
            u_prop = inf.action(t, z)
            if t > 0:
                kf.update(t, z)
            np.testing.assert_allclose(kf.estimate(t), inf.estimate(t), rtol=0, atol=1e-9)
            # the observation with the filter features is the same from either filter
            scaler = spaces.make_scaler(ctx.cfg, ctx.plant)
            np.testing.assert_allclose(scaler.observe(kf, t), scaler.observe(inf, t), atol=1e-6)
            u = np.clip(u_prop + rng.normal(0, 0.3, 1), 0, 10)  # a foreign input
            inf.apply(t, u)
            kf.apply(t, u)
            x = ctx.sim.step(x, u, d[t])
            z = measure_online(x, ctx.plant, ctx.cfg.disturbance, rng)
        y = measure_lab(x, ctx.plant, ctx.cfg.disturbance, rng)
        inf.end_batch(z, y)
        kf.end_batch(z, y)
        np.testing.assert_allclose(kf.x_post, inf.x_post, rtol=0, atol=1e-9)
        np.testing.assert_allclose(kf.estimate(ctx.model.N), inf.estimate(ctx.model.N), atol=1e-9)


def test_lean_controller_matches_sb3_deterministic(ctx, agent):
    lean = LeanController.from_model(agent, ctx.model, ctx.plant, ctx.cfg)
    dist = DisturbanceProcess(ctx.cfg.disturbance, ctx.model.N, np.random.default_rng(41))
    for i in range(2):
        lean.start_batch()
        x, z = ctx.sim.plant.x0.copy(), None
        rng = np.random.default_rng([41, i])
        d = dist.next_batch()
        flows = []
        for t in range(ctx.model.N):
            u = lean.action(t, z)
            raw, _ = agent.predict(lean.last["obs"], deterministic=True)
            sb3_flow = float(np.clip(spaces.input_from_raw(raw[0], 0.0, 10.0), 0.0, 10.0))
            assert u[0] == pytest.approx(sb3_flow, abs=1e-5)
            flows.append(u[0])
            x = ctx.sim.step(x, u, d[t])
            z = measure_online(x, ctx.plant, ctx.cfg.disturbance, rng)
        lean.end_batch(z, measure_lab(x, ctx.plant, ctx.cfg.disturbance, rng))
        assert 0.0 < np.mean(flows) < 10.0


def test_theta_episode_fixes_the_eq44_schedule(ctx, agent):
    K = 4
    for k_fixed in (0, 2, K):
        env = make(ctx, "fusion", seed=6, K=K, theta_episode=k_fixed)
        obs, _ = env.reset(seed=6)
        trunc = False
        while not trunc:
            act, _ = agent.predict(obs, deterministic=True)
            obs, _, _, trunc, info = env.step(act)
            assert env.episode == 1  # the env's own counter is not what Eq. 44 sees
            expected = rewards.theta_weight(info["a"], info["u_ilc"], k_fixed, K, 1.1)
            assert _s(info["theta"]) == pytest.approx(_s(expected), abs=1e-15)
        if k_fixed == K:
            assert info["episode_metrics"]["theta_mean"] == 0.0
        else:
            assert info["episode_metrics"]["theta_mean"] > 0.0


@pytest.mark.parametrize("kind", ["fusion", "plant"])
def test_full_cooling_forces_infeasible_qp_episode_completes_and_counts(ctx, kind):
    """A foreign input (the agent's full cooling, θ = 0) makes the informer's QP
    lose feasibility on the temperature bounds (the LTV prediction with the past fixed at
    10 L/s leaves [298, 378] K); the soft constraints keep it solvable, every softened solve
    is counted per batch, and the run goes on."""
    kw = {"theta_override": 0.0} if kind == "fusion" else {}
    env = make(ctx, kind, seed=3, **kw)
    full = _s(spaces.raw_from_input(10.0, 0.0, 10.0))
    steps, fallbacks = 0, []
    env.reset(seed=3)
    for _ in range(2):
        trunc = False
        while not trunc:
            _, r, _, trunc, info = env.step(np.array([full], np.float32))
            steps += 1
            assert _s(info["u"]) == 10.0 and np.isfinite(r)
            assert 0.0 <= _s(info["u_ilc_next"]) <= 10.0 or trunc
        fallbacks.append(info["episode_metrics"]["fallbacks"])
        assert np.isfinite(list(info["episode_metrics"].values())).all()
        env.reset()
    assert steps == 2 * ctx.model.N
    assert fallbacks[0] > 0  # the first batch: the QP needed its slack
    assert fallbacks == [float(f) for f in env.informer.fallback_history]
    assert [m["fallbacks"] for m in env.episode_log] == fallbacks
    # the informer acting alone on the same realizations never needs the slack
    alone = make(ctx, "fusion", seed=3, theta_override=1.0)
    assert envs.run_episode(alone, None, seed=3)["fallbacks"] == 0.0


def test_fallbacks_reach_the_evaluation_rows(ctx):
    def full_cooling(obs):
        return spaces.raw_from_input(np.array([10.0]), 0.0, 10.0)

    rows = evaluate_modes(
        ctx.cfg,
        ctx.plant,
        ctx.model,
        ctx.sim,
        full_cooling,
        seed=3,
        episodes=1,
        modes=("agent_alone", "informer_alone"),
        stream=envs.ONLINE_STREAM,  # the realizations of the test above
    )
    by_mode = {r["mode"]: r for r in rows}
    assert by_mode["agent_alone"]["fallbacks"] > 0
    assert by_mode["informer_alone"]["fallbacks"] == 0.0
    with pytest.raises(ValueError, match="needs an agent"):
        evaluate_modes(
            ctx.cfg, ctx.plant, ctx.model, ctx.sim, None, seed=3, episodes=1, modes=("fused",)
        )


def test_filter_features_are_the_free_prediction(ctx):
    """The features hold the filter's disturbance information and nothing of the plan:
    changing the remaining planned inputs (and x̂ with them, as the filter does) leaves them
    unchanged; with the nominal plan they are x̂'s rows; they match an independent
    LTV prediction of the remaining-inputs-nominal trajectory."""
    inf = _informer(ctx)
    rng = np.random.default_rng(5)
    dist = DisturbanceProcess(ctx.cfg.disturbance, ctx.model.N, np.random.default_rng(6))
    d = dist.next_batch()
    x, z, t_check = ctx.sim.plant.x0.copy(), None, 17
    for t in range(t_check):
        u = inf.action(t, z)
        inf.apply(t, u)
        x = ctx.sim.step(x, u, d[t])
        z = measure_online(x, ctx.plant, ctx.cfg.disturbance, rng)
    inf.action(t_check, z)
    plant, model, N, nx = ctx.plant, ctx.model, ctx.model.N, ctx.model.nx
    feats = spaces.filter_features(inf, t_check, plant, spaces.FEATURES, 3)
    # independent: x̂ under u_cur, minus the LTV response to the planned deviation from nominal
    du = inf.u_cur.copy() - model.u_nom.reshape(-1)
    du[:t_check] = 0.0  # the inputs already applied stay in
    free = inf.x_hat - model.predict(du).reshape(-1)
    rows = [(t_check + j - 1) * nx + plant.i_tracked for j in (1, 2, 3)]
    np.testing.assert_allclose(feats[:3], free[rows] / plant.track_unit, atol=1e-9)
    last = (N - 1) * nx + plant.i_product
    np.testing.assert_allclose(feats[3], free[last] / plant.product_unit, atol=1e-9)
    # a different future plan, with x̂ moved by its effect: the same features
    plan = inf.kf.u_cur.copy()
    plan[t_check:] += 0.3
    shift = model.Psi_u[:, t_check:] @ (plan[t_check:] - inf.kf.u_cur[t_check:])
    inf.kf.x_hat += shift
    inf.kf.u_cur[:] = plan
    again = spaces.filter_features(inf, t_check, plant, spaces.FEATURES, 3)
    np.testing.assert_allclose(again, feats, atol=1e-9)
    assert np.abs(shift).max() > 0.01  # the plan change did move x̂


def test_shield_keeps_an_unsafe_agent_inside_the_constraints(ctx):
    """Full cooling with the agent in charge (k = K: θ = 0 in Eq. 44): without the shield
    the plant leaves its temperature band; with it, the unsafe steps get the informer's
    proposal (θ = 1 there), the band holds and every replaced step is counted."""
    from dataclasses import replace

    full = spaces.raw_from_input(np.array([10.0]), 0.0, 10.0)
    # a tighter band (the nominal stays inside it) that full cooling breaks
    lb = ctx.plant.x_lb.copy()
    lb[ctx.plant.i_tracked] = 321.0
    plant = replace(ctx.plant, x_lb=lb)
    assert ctx.model.x_nom[1:, plant.i_tracked].min() > 321.0
    out = {}
    for shield in (False, True):
        cfg = ctx.cfg.model_copy(
            update={"online": ctx.cfg.online.model_copy(update={"shield": shield})}
        )
        env = envs.OnlineFusionEnv(cfg, ctx.model, plant, ctx.sim, seed=3, K=4, theta_episode=4)
        out[shield] = envs.run_episode(env, lambda o: full, seed=3)
    assert out[False]["violations"] > 0 and out[False]["shield_steps"] == 0
    assert out[True]["violations"] == 0 and out[True]["shield_steps"] > 0
    assert 0 < out[True]["theta_mean"] <= 1  # θ = 1 on the replaced steps only


@pytest.mark.parametrize("tol", [0.0, 1e-3, -1e-3])
def test_the_shield_decides_as_its_definition_says(ctx, tol):
    """``shield(t, u)`` gives the proposal exactly when the plan with ``u`` at ``t`` violates
    the path rows by more than ``tol`` over the plan with the proposal (both computed
    here), else ``u``: it may skip the proposal's check when ``u``'s plan violates nothing,
    and must not decide otherwise. Random inputs at every step of a batch under a tight
    band, so that both answers occur (with ``tol < 0`` every input differing from the
    proposal is replaced)."""
    from dataclasses import replace

    lb = ctx.plant.x_lb.copy()
    lb[ctx.plant.i_tracked] = 321.0
    plant = replace(ctx.plant, x_lb=lb)
    env = envs.OnlineFusionEnv(ctx.cfg, ctx.model, plant, ctx.sim, seed=3, K=4, theta_episode=4)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    answers = []
    for t in range(env.N):
        inf = env.informer
        rows, nu = inf.qp.rows, inf.nu
        for u in rng.uniform(0.0, 10.0, size=(6, nu)):
            plan = inf.plan.reshape(-1).copy()
            safe = rows.violation(inf.kf.x_hat, inf.kf.u_cur, plan, t)
            plan[t * nu : (t + 1) * nu] = u
            unsafe = rows.violation(inf.kf.x_hat, inf.kf.u_cur, plan, t)
            got, hit = inf.shield(t, u, tol=tol)
            expected = unsafe > safe + tol
            assert hit == expected
            np.testing.assert_array_equal(got, inf.plan[t] if expected else u)
            answers.append(hit)
        env.step(np.array([0.0], np.float32))
    assert any(answers) and (tol < 0 or not all(answers))  # a negative tol replaces all


@pytest.mark.parametrize("kind", ["pretrain", "fusion", "plant"])
def test_a_non_finite_action_is_refused_at_the_step(ctx, kind):
    """A diverged policy stops at the step that received its NaN, with the step named
    (torch's argument checks of distributions are off in training)."""
    env = make(ctx, kind, seed=2)
    env.reset(seed=2)
    env.step(np.array([0.0], np.float32))
    with pytest.raises(ValueError, match=r"step 1: the agent's action \[nan\] is not finite"):
        env.step(np.array([np.nan], np.float32))
