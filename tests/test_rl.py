"""Agent building blocks: Eq. 44, Eq. 43, Table 3, rewards, scaling, PPO per Table 2, BC."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from ilcirl_core import stages
from ilcirl_core.config import load_config
from ilcirl_core.deploy import NumpyActor
from ilcirl_core.rl import agent_io, ppo, rewards, spaces, threads
from ilcirl_core.rl.bc import behaviour_clone


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    with threads.torch_threads(1):
        yield


@pytest.fixture(scope="module")
def cfg():
    return load_config("configs/quick.yaml", ["ppo.n_steps=80", "ppo.batch_size=40"])


class TrackEnv(gym.Env):
    """Tiny seeded env (no plant): 40 steps, reward for a raw action near a target."""

    def __init__(self, target: float = -0.86) -> None:
        self.observation_space = spaces.ObservationScaler((0.0,) * 4, (1.0,) * 4).space()
        self.action_space = spaces.raw_action_space(1)
        self.target = target

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.np_random.normal(size=4).astype(np.float32), {}

    def step(self, action):
        self.t += 1
        obs = self.np_random.normal(size=4).astype(np.float32)
        return obs, -abs(float(action[0]) - self.target), False, self.t >= 40, {}


# ------------------------------------------------------------------------ Eq. 44, Eq. 43
@pytest.mark.parametrize(
    ("a", "u", "k", "K", "expected"),
    [
        (0.5, 0.5, 1, 10, 0.0),  # agreement: no informer weight
        (1.5, 0.5, 0, 10, 1.0 - math.exp(-1.1)),  # |a − u| = 1, full schedule
        (1.5, 0.5, 5, 10, 0.5 * (1.0 - math.exp(-1.1))),  # half-way through training
        (0.5, 2.5, 1, 4, 0.75 * (1.0 - math.exp(-2.2))),  # |a − u| = 2, k = 1 of 4
        (9.0, 0.0, 10, 10, 0.0),  # last episode: agent alone
        (9.0, 0.0, 12, 10, 0.0),  # beyond K: schedule clipped at 0
    ],
)
def test_theta_eq44_hand_values(a, u, k, K, expected):
    assert float(rewards.theta_weight(a, u, k, K, 1.1)) == pytest.approx(expected, abs=1e-15)


def test_theta_gain_scale_and_bounds():
    assert float(rewards.theta_weight(2.0, 0.0, 0, 5, gain=0.5)) == pytest.approx(1 - math.exp(-1))
    # the input scale divides the difference: |a − u| = 4 in units of 2 is |a − u| = 2 in 1
    assert float(rewards.theta_weight(4.0, 0.0, 0, 5, scale=2.0)) == pytest.approx(
        float(rewards.theta_weight(2.0, 0.0, 0, 5))
    )
    for d in (0.0, 0.1, 1.0, 10.0):
        th_ = float(rewards.theta_weight(d, 0.0, 1, 3))
        assert 0.0 <= th_ < 1.0
    with pytest.raises(ValueError, match="K=0"):
        rewards.theta_weight(1.0, 0.0, 0, 0)


def test_theta_is_elementwise_for_two_inputs():
    th2 = rewards.theta_weight([1.0, 0.0], [0.0, 0.0], 0, 4, 1.1, scale=[1.0, 1.0])
    np.testing.assert_allclose(th2, [1 - math.exp(-1.1), 0.0])
    u, th_, hit = rewards.fuse(
        [1.0, 5.0], [0.0, 5.0], 0, 4, gain=1.1, scale=[1.0, 1.0], u_lb=[0, 0], u_ub=[10, 10]
    )
    assert not hit
    np.testing.assert_allclose(th_, th2)
    np.testing.assert_allclose(u, [th2[0] * 0.0 + (1 - th2[0]) * 1.0, 5.0])


def test_fuse_eq43_and_clipping():
    f = lambda a, u, t: float(rewards.fused_input(a, u, t, 0.0, 10.0)[()])  # noqa: E731
    assert f(3.0, 1.0, 0.25) == pytest.approx(0.25 * 1.0 + 0.75 * 3.0)
    assert f(3.0, 1.234567, 1.0) == 1.234567  # θ = 1: the informer exactly
    assert f(3.0, 1.0, 0.0) == 3.0
    assert f(-4.0, 0.0, 0.1) == 0.0
    assert f(14.0, 10.0, 0.1) == 10.0
    u, th_, _ = rewards.fuse(
        3.0, 1.0, 2, 5, gain=1.1, scale=1.0, u_lb=0, u_ub=10, theta_override=1.0
    )
    assert float(u) == 1.0 and float(th_) == 1.0
    # a shield that refuses every input: the proposal is applied, with θ = 1
    u, th_, hit = rewards.fuse(
        3.0,
        1.0,
        2,
        5,
        gain=1.1,
        scale=1.0,
        u_lb=0,
        u_ub=10,
        shield=lambda v: (np.array([1.0]), True),
    )
    assert hit and float(u[0]) == 1.0 and float(th_) == 1.0


# ----------------------------------------------------------------------------- Table 3
@pytest.mark.parametrize(
    ("err", "r"),
    [
        (0.0, 300),
        (0.0499, 300),
        (0.05, 100),
        (0.0999, 100),
        (0.1, 50),
        (0.4999, 50),
        (0.5, 0),
        (0.999, 0),
        (1.0, -5),
        (1.999, -5),
        (2.0, -20),
        (3.499, -20),
        (3.5, -50),
        (4.999, -50),
        (5.0, -100),
        (80.0, -100),
        (-0.07, 100),  # |x − x_ref|
    ],
)
def test_table3_boundaries(err, r):
    assert rewards.discrete_reward(err) == r


def test_rewards_hand_values():
    assert rewards.imitation_reward(1.5, 0.5, "abs") == -1.0  # Eq. 58
    assert rewards.imitation_reward(-1.5, 0.5, "squared") == -4.0  # Algorithm 1 line 10
    # two inputs in their scales: |1 − 0|/1 + |30 − 10|/10
    assert rewards.imitation_reward([1.0, 30.0], [0.0, 10.0], "abs", [1.0, 10.0]) == -3.0
    # Eqs. 59-60: α·(−|a − u|) + β·r_d = 10·(−0.5) + 0.1·50
    assert rewards.online_reward(1.0, 0.5, 0.3, 10.0, 0.1) == pytest.approx(0.0)
    assert rewards.online_reward(0.5, 0.5, 0.01, 10.0, 0.1) == pytest.approx(30.0)
    # baseline: β·r_d − w·e² = 0.1·(−20) − 2·9
    assert rewards.baseline_reward(3.0, 0.1, 2.0) == pytest.approx(-20.0)


# ------------------------------------------------------------------------------ scaling
def test_action_scaling():
    f = lambda r: float(spaces.input_from_raw(r, 0.0, 10.0))  # noqa: E731
    assert (f(-1.0), f(1.0), f(0.0)) == (0.0, 10.0, 5.0)
    assert f(-3.0) == -10.0  # the wide SB3 box reaches below the lower bound
    assert f(3.0) == 20.0
    u = np.array([0.02, 0.7, 1.25, 9.9])
    back = spaces.input_from_raw(spaces.raw_from_input(u, 0.0, 10.0), 0.0, 10.0)
    np.testing.assert_allclose(back, u, rtol=0, atol=1e-14)
    two = spaces.input_from_raw([-1.0, 1.0], [0.0, 100.0], [10.0, 400.0])  # per input
    np.testing.assert_allclose(two, [0.0, 400.0])
    box = spaces.raw_action_space(2)
    assert box.dtype == np.float32 and box.shape == (2,)
    assert box.low[0] == -spaces.RAW_ACTION_BOUND


def test_observation_scaling(cfg):
    plant = stages.model_plant(cfg)
    sc = spaces.make_scaler(cfg, plant)
    lo, hi = plant.constraints.lb[0], plant.constraints.ub[0]  # the temperature band
    obs = sc(np.array([1.0, 0.0, lo, hi]), 0)
    np.testing.assert_allclose(obs, [1.0, -1.0, -1.0, 1.0])
    state_only = spaces.ObservationScaler(sc.center, sc.half_range)
    assert obs.dtype == np.float32 and state_only.space().contains(obs)
    # the default observation appends the filter features: 3 steps of T and C_B(T_f)
    assert sc.dim == 4 + cfg.ppo.observation_horizon + 1
    sc_t = spaces.ObservationScaler(sc.center, sc.half_range, observe_time=True, steps=40)
    o = sc_t(np.array([0.5, 0.5, 338.0, 338.0]), 10)
    np.testing.assert_allclose(o, [0.0, 0.0, 0.0, 0.0, 0.25])
    far = sc(np.array([0.5, 0.5, 5000.0, 338.0]), 3)  # clipped into the declared space
    assert state_only.space().contains(far)


# ------------------------------------------------------------------------ PPO, Table 2
def test_ppo_architecture_and_two_learning_rates(cfg):
    model = ppo.make_ppo(cfg, TrackEnv(), seed=0)
    pol = model.policy
    assert isinstance(pol, ppo.TwoGroupPolicy)
    for net in (pol.mlp_extractor.policy_net, pol.mlp_extractor.value_net):
        kinds = [type(m).__name__ for m in net]
        assert kinds == ["Linear", "Tanh", "Linear", "Tanh"]
        assert net[0].out_features == 100 and net[2].out_features == 100
    groups = {g["name"]: g for g in pol.optimizer.param_groups}
    assert groups["actor"]["lr"] == 5e-5 and groups["critic"]["lr"] == 1e-4
    ids = {n: {id(p) for p in groups[n]["params"]} for n in groups}
    assert id(pol.log_std) in ids["actor"]
    assert all(id(p) in ids["critic"] for p in pol.value_net.parameters())
    assert not ids["actor"] & ids["critic"]
    assert ids["actor"] | ids["critic"] == {id(p) for p in pol.parameters()}
    assert (model.n_epochs, model.gamma, model.ent_coef, model.device.type) == (
        cfg.ppo.n_epochs,
        0.99,
        0.02,
        "cpu",
    )
    model.learn(160)
    groups = {g["name"]: g["lr"] for g in pol.optimizer.param_groups}
    assert groups == {"actor": 5e-5, "critic": 1e-4}  # SB3's schedule did not overwrite them


def test_group_clipping_is_per_group():
    a = th.nn.Parameter(th.zeros(3))
    c = th.nn.Parameter(th.zeros(3))
    opt = ppo.GroupClippedAdam(
        [
            {"params": [a], "lr": 1e-3, "max_grad_norm": 0.5},
            {"params": [c], "lr": 1e-3, "max_grad_norm": 0.5},
        ]
    )
    a.grad = th.tensor([0.1, 0.0, 0.0])
    c.grad = th.tensor([300.0, 400.0, 0.0])
    opt.step()
    assert th.equal(a.grad, th.tensor([0.1, 0.0, 0.0]))  # untouched by the critic's norm
    assert float(c.grad.norm()) == pytest.approx(0.5, rel=1e-5)


def _adam_forms_used(monkeypatch) -> list[str]:
    """The names of torch's Adam implementations each later step runs ("loop", "foreach")."""
    import torch.optim.adam as adam

    used: list[str] = []
    for name, form in (("_single_tensor_adam", "loop"), ("_multi_tensor_adam", "foreach")):
        fn = getattr(adam, name)
        monkeypatch.setattr(
            adam, name, lambda *a, _f=fn, _n=form, **k: used.append(_n) or _f(*a, **k)
        )
    return used


def _trained(cfg, foreach: bool, monkeypatch) -> tuple[list[th.Tensor], dict, set[str]]:
    monkeypatch.setattr(ppo.GroupClippedAdam, "foreach", foreach)
    used = _adam_forms_used(monkeypatch)
    m = ppo.make_ppo(cfg, TrackEnv(), seed=4)
    m.learn(240)  # three updates of two minibatches each, both groups clipped
    state = m.policy.optimizer.state_dict()
    return [p.detach().clone() for p in m.policy.parameters()], state, set(used)


def test_adam_in_its_foreach_form_trains_as_the_per_tensor_loop_bit_for_bit(cfg, monkeypatch):
    """The stages' optimizer steps in torch's foreach form; torch's loop is the reference."""
    loop, loop_state, loop_used = _trained(cfg, False, monkeypatch)
    fe, fe_state, fe_used = _trained(cfg, True, monkeypatch)
    assert (loop_used, fe_used) == ({"loop"}, {"foreach"})  # each run took the form it names
    initial = list(ppo.make_ppo(cfg, TrackEnv(), seed=4).policy.parameters())
    assert not any(th.equal(a, b) for a, b in zip(loop, initial, strict=True))  # every one moved
    assert all(th.equal(a, b) for a, b in zip(loop, fe, strict=True))
    assert fe_state["param_groups"] == loop_state["param_groups"]  # a saved agent unchanged
    assert [g["foreach"] for g in fe_state["param_groups"]] == [None, None]
    for s_loop, s_fe in zip(loop_state["state"].values(), fe_state["state"].values(), strict=True):
        assert all(th.equal(s_loop[k], s_fe[k]) for k in ("step", "exp_avg", "exp_avg_sq"))


def test_behaviour_cloning_in_adams_foreach_form_equals_the_loop_bit_for_bit(cfg, monkeypatch):
    rng = np.random.default_rng(5)
    obs = rng.normal(size=(120, 4)).astype(np.float32)
    u = rng.uniform(0.0, 10.0, 120)
    found = []
    used = _adam_forms_used(monkeypatch)
    for foreach in (False, True):
        m = ppo.make_ppo(cfg, TrackEnv(), seed=5)
        used.clear()
        res = behaviour_clone(
            m, obs, u, cfg.pretrain, batch_size=40, seed=5, u_lb=0.0, u_ub=10.0, foreach=foreach
        )
        assert set(used) == {"foreach" if foreach else "loop"}
        found.append(([p.detach().clone() for p in m.policy.parameters()], res.loss))
    (p_loop, loss_loop), (p_fe, loss_fe) = found
    assert loss_fe == loss_loop and len(loss_fe) == cfg.pretrain.bc_epochs
    assert all(th.equal(a, b) for a, b in zip(p_loop, p_fe, strict=True))
    initial = list(ppo.make_ppo(cfg, TrackEnv(), seed=5).policy.parameters())
    assert not all(th.equal(a, b) for a, b in zip(p_loop, initial, strict=True))  # it learnt


def test_the_policy_switches_its_modules_mode_only_when_it_changes(cfg, monkeypatch):
    pol = ppo.make_ppo(cfg, TrackEnv(), seed=0).policy
    pol.set_training_mode(True)
    assert all(m.training for m in pol.modules())
    pol.set_training_mode(False)
    assert not any(m.training for m in pol.modules())
    walks = []
    train = th.nn.Module.train
    monkeypatch.setattr(
        th.nn.Module, "train", lambda m, mode=True: walks.append(m) or train(m, mode)
    )
    pol.set_training_mode(False)  # as predict does before every action
    assert walks == []
    pol.set_training_mode(True)
    assert walks and all(m.training for m in pol.modules())


def test_a_global_clip_at_inf_leaves_every_gradient_as_it_is():
    """Why the update with the imitation term skips SB3's global clip when it is off (inf)."""
    gen = th.Generator().manual_seed(0)
    params = [th.nn.Parameter(th.zeros(s)) for s in ((7, 5), (5,), (3,))]
    for p in params:
        p.grad = th.randn(p.shape, generator=gen) * 1e3
    params[-1].grad[0] = -0.0  # a signed zero stays one
    before = [p.grad.clone() for p in params]
    th.nn.utils.clip_grad_norm_(params, float("inf"))
    assert all(th.equal(p.grad, b) for p, b in zip(params, before, strict=True))
    assert all(th.equal(p.grad.signbit(), b.signbit()) for p, b in zip(params, before, strict=True))


def test_seeded_training_reproducible_and_reload(cfg, tmp_path):
    def train():
        m = ppo.make_ppo(cfg, TrackEnv(), seed=3)
        m.learn(160)
        return m

    m1, m2 = train(), train()
    s1, s2 = agent_io.policy_state(m1), agent_io.policy_state(m2)
    assert all(th.equal(s1[k], s2[k]) for k in s1)
    assert not all(
        th.equal(s1[k], agent_io.policy_state(ppo.make_ppo(cfg, TrackEnv(), 3))[k]) for k in s1
    )  # training changed something
    blob = agent_io.save_agent(m1)
    assert blob == agent_io.save_agent(m2)  # the same agent, the same bytes (artifact checksums)
    back = agent_io.load_agent(blob)
    assert isinstance(back, ppo.IlcirlPPO)
    assert {g["name"]: g["lr"] for g in back.policy.optimizer.param_groups} == {
        "actor": 5e-5,
        "critic": 1e-4,
    }
    obs = np.random.default_rng(0).normal(size=(20, 4)).astype(np.float32)
    a1, _ = m1.predict(obs, deterministic=True)
    a2, _ = back.predict(obs, deterministic=True)
    np.testing.assert_array_equal(a1, a2)


def test_training_writes_nothing_to_the_temporary_directory(cfg, tmp_path, monkeypatch, capsys):
    """SB3's default logger makes an empty ``SB3-<date>`` folder in the temporary directory
    at every ``learn``; a new agent, a reloaded one and a verbose one make none, and the
    verbose one still prints SB3's table."""
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    m = ppo.make_ppo(cfg, TrackEnv(), seed=3)
    m.learn(80)
    back = agent_io.load_agent(agent_io.save_agent(m))
    back.set_env(TrackEnv())
    back.learn(80)
    assert capsys.readouterr().out == ""
    loud = ppo.make_ppo(cfg, TrackEnv(), seed=3, verbose=1)
    loud.learn(80)
    assert "total_timesteps" in capsys.readouterr().out
    assert list(tmp_path.iterdir()) == []


def test_numpy_actor_matches_sb3(cfg):
    m = ppo.make_ppo(cfg, TrackEnv(), seed=1)
    m.learn(80)
    with th.no_grad():  # make the mean reach the clip region for some inputs
        m.policy.action_net.weight.mul_(400.0)
    actor = NumpyActor(m.policy)
    obs = np.random.default_rng(1).normal(scale=2.0, size=(64, 4)).astype(np.float32)
    sb3, _ = m.predict(obs, deterministic=True)
    np.testing.assert_allclose(actor(obs), sb3, rtol=0, atol=1e-5)
    assert np.any(np.abs(sb3) == spaces.RAW_ACTION_BOUND)
    policy = ppo.as_policy(m)
    single = np.array([policy(o)[0] for o in obs[:5]])
    np.testing.assert_allclose(actor(obs[:5]).ravel(), single, atol=1e-5)


def test_bc_reaches_interior_of_flow_range(cfg):
    """BC on a nominal-like profile (0.02-1.25 L/s): the mean is not stuck at 0 L/s."""
    m = ppo.make_ppo(cfg, TrackEnv(), seed=0)
    t = np.arange(40) / 40
    u = 0.02 + 1.23 * np.sin(np.pi * t) ** 2
    obs = np.stack([1 - t, t, np.sin(np.pi * t), np.cos(np.pi * t)], axis=1).astype(np.float32)
    obs = np.tile(obs, (5, 1))
    u = np.tile(u, 5)
    res = behaviour_clone(
        m, obs, u, cfg.pretrain, batch_size=40, seed=0, u_lb=0.0, u_ub=10.0, log_std=-1.5
    )
    assert res.samples == 200 and len(res.loss) == cfg.pretrain.bc_epochs
    assert res.loss[-1] < 0.1 * res.loss[0]
    flows = spaces.input_from_raw(m.predict(obs[:40], deterministic=True)[0].ravel(), 0, 10)
    assert np.mean(np.abs(flows - u[:40])) < 0.1  # L/s
    assert flows.max() > 1.0 and np.all(flows > -0.2)
    assert float(m.policy.log_std.detach()[0]) == -1.5


def test_policy_mean_is_sb3s_distribution_mean_with_its_gradients(cfg):
    """The short mean path gives the values and gradients of SB3's ``get_distribution``."""
    from ilcirl_core.rl.imitation import policy_mean

    m = ppo.make_ppo(cfg, TrackEnv(), seed=3)
    obs = th.as_tensor(np.random.default_rng(3).normal(size=(32, 4)).astype(np.float32))
    params = list(m.policy.parameters())
    ours = policy_mean(m.policy, obs)
    theirs = m.policy.get_distribution(obs).distribution.mean
    assert th.equal(ours, theirs)
    g_ours = th.autograd.grad((ours**2).sum(), params, allow_unused=True)
    g_theirs = th.autograd.grad((theirs**2).sum(), params, allow_unused=True)
    for a, b in zip(g_ours, g_theirs, strict=True):
        assert (a is None and b is None) or th.equal(a, b)
    assert any(g is not None for g in g_ours)


class _CountingEnv(gym.Env[np.ndarray, np.ndarray]):
    """Episodes of ``steps`` steps that report ``episode_metrics`` at their end, and count
    every step taken."""

    def __init__(self, steps: int) -> None:
        self.observation_space = gym.spaces.Box(-1, 1, shape=(2,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1, 1, shape=(1,), dtype=np.float32)
        self.steps, self.t, self.taken = steps, 0, 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2, np.float32), {}

    def step(self, action: np.ndarray):
        self.t += 1
        self.taken += 1
        info = {"episode_metrics": {"cost": float(action[0]) ** 2}} if self.t == self.steps else {}
        return np.zeros(2, np.float32), -(float(action[0]) ** 2), False, self.t == self.steps, info


@pytest.mark.parametrize(("K", "updates"), [(4, 2), (3, 1)])
def test_an_episode_that_completes_a_rollout_is_learnt_before_its_evaluation(
    K: int, updates: int
) -> None:
    """Rollouts of two 5-step episodes: the update after episodes 2 and 4 comes before
    their ``on_episode`` call (which sees the agent that learnt from them); a last episode
    that completes its rollout is learnt from, one inside a rollout stops training at once,
    and no step is taken after the K-th episode either way."""
    from stable_baselines3 import PPO

    from ilcirl_core.rl.ppo import quiet_logger
    from ilcirl_core.rl.training import train_episodes

    env = _CountingEnv(5)
    agent = PPO("MlpPolicy", env, n_steps=10, batch_size=5, n_epochs=2, seed=0, device="cpu")
    agent.set_logger(quiet_logger(0))  # SB3's default logger leaves a folder in /tmp
    seen: dict[int, int] = {}  # episodes done -> PPO updates done when on_episode ran
    cb = train_episodes(agent, K, 5, on_episode=lambda n: seen.update({n: agent._n_updates}))
    n_epochs = agent.n_epochs
    assert len(cb.rows) == K and env.unwrapped.taken == 5 * K
    assert agent._n_updates == updates * n_epochs and len(cb.diagnostics) == updates
    expected = {1: 0, 2: 1, 3: 1, 4: 2}  # rollouts end with episodes 2 and 4
    assert seen == {n: expected[n] * n_epochs for n in range(1, K + 1)}
