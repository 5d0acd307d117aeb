"""The photo-production plant (Bradford et al. 2020): config, model, simulator, RTO, LTV."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ilcirl_core import stages
from ilcirl_core.config import ConfigError, config_from_dict, load_config
from ilcirl_core.ltv import linearize_step, propagate_ltv
from ilcirl_core.plant_registry import build_plant, plant_entry, plant_kinds
from ilcirl_core.plants import BatchReactorConfig, PhotoProductionConfig
from ilcirl_core.plants.photo_production import SCENARIOS, make_photo_production
from ilcirl_core.simulate import Simulator
from tests.helpers import ROOT, config, rto_ltv

QUICK = "photo_quick"

# ------------------------------------------------------------------------------- config


def test_photo_yaml_holds_the_literature_constants():
    cfg = load_config(ROOT / "configs" / "photo.yaml")
    p = cfg.plant
    assert isinstance(p, PhotoProductionConfig) and p.kind == "photo_production"
    assert (p.mu_m, p.mu_d, p.Y_NX, p.k_m, p.k_d) == (0.0572, 0.0, 504.5, 0.00016, 0.281)
    assert (p.k_s, p.k_i, p.K_N) == (178.9, 447.1, 393.1)  # the uncertain ones
    assert (p.k_sq, p.k_iq, p.K_Nq) == (23.51, 800.0, 16.89)
    assert p.x0 == (1.0, 150.0, 0.0)
    assert (p.I_min, p.I_max, p.F_min, p.F_max) == (120, 400, 0, 40)
    assert (p.cN_max, p.ratio_max) == (800.0, 0.011)
    assert (cfg.time.horizon, cfg.time.steps, cfg.dt) == (240.0, 12, 20.0)
    assert cfg.disturbance.m == (4e-4, 0.1) and cfg.disturbance.n == (4e-4, 1e-8)
    # the true plant: the light offset and the three uncertain parameters at 1 std (slower)
    assert cfg.disturbance.offset == (-20.0, 0.0) and cfg.disturbance.random_walk_bound == 20
    assert cfg.disturbance.plant_overrides == {"k_s": 196.79, "k_i": 402.39, "K_N": 432.41}
    for name, nominal, sign in (("k_s", 178.9, 1), ("k_i", 447.1, -1), ("K_N", 393.1, 1)):
        assert cfg.disturbance.plant_overrides[name] == pytest.approx(nominal * (1 + sign * 0.1))


def test_photo_quick_yaml_has_the_same_physics():
    full, quick = config("photo"), config(QUICK)
    for section in ("plant", "time", "rto", "disturbance"):
        assert getattr(full, section) == getattr(quick, section)
    assert quick.ilc.batches < full.ilc.batches
    # the same informer
    assert quick.ilc.model_copy(update={"batches": full.ilc.batches}) == full.ilc
    for field in ("observation", "observation_horizon", "observe_time"):
        assert getattr(quick.ppo, field) == getattr(full.ppo, field)
    assert quick.online.log_std_init == full.online.log_std_init


def test_plant_section_is_a_union_discriminated_by_kind():
    assert {"batch_reactor", "photo_production"} <= set(plant_kinds())
    assert isinstance(config_from_dict({}).plant, BatchReactorConfig)  # the default
    # a section without kind is the reactor (existing configs and overrides keep working)
    assert isinstance(config_from_dict({"plant": {"T_max": 350.0}}).plant, BatchReactorConfig)
    cfg = config_from_dict({"plant": {"kind": "photo_production", "k_s": 190.0}})
    assert isinstance(cfg.plant, PhotoProductionConfig) and cfg.plant.k_s == 190.0
    with pytest.raises(
        ConfigError,
        match=r"'plant\.kind' = 'fermenter': not a kind; the kinds are 'batch_reactor', 'photo",
    ):
        config_from_dict({"plant": {"kind": "fermenter"}})
    with pytest.raises(
        ConfigError,
        match=r"'plant\.T_max' = 300\.0: not a field; the fields of 'plant' \(kind 'pho",
    ):
        config_from_dict({"plant": {"kind": "photo_production", "T_max": 300.0}})
    with pytest.raises(ConfigError, match=r"I_min=500\.0 must be below I_max=400\.0"):
        load_config(ROOT / "configs" / f"{QUICK}.yaml", ["plant.I_min=500"])
    # the reactor's config hash does not depend on the union
    assert config_from_dict({}).config_hash() == config_from_dict({"plant": {}}).config_hash()


def test_plant_overrides_are_checked_against_the_photo_fields():
    path = ROOT / "configs" / f"{QUICK}.yaml"
    cfg = load_config(path, ["disturbance.plant_overrides.k_s=196.79"])
    true = stages.true_plant(cfg)
    x, u = np.array([2.0, 300.0, 0.01]), np.array([250.0, 10.0])
    f_true = np.asarray(true.rhs(x, u, [0.0])).ravel()
    f_model = np.asarray(stages.model_plant(cfg).rhs(x, u, [0.0])).ravel()
    assert f_true[0] < f_model[0]  # larger k_s: slower growth
    with pytest.raises(ConfigError, match="kinetics_scale"):
        load_config(path, ["disturbance.plant_overrides.kinetics_scale=1.05"])


def test_scenarios_are_registered_and_load():
    entry = plant_entry("photo_production")
    assert entry.config is PhotoProductionConfig
    assert {"paper", "stationary", "no_mismatch", "mismatch_ks"} <= set(entry.scenarios)
    assert entry.scenarios == SCENARIOS
    for name, overrides in SCENARIOS.items():
        cfg = load_config(ROOT / "configs" / f"{QUICK}.yaml", list(overrides))
        build_plant(cfg.plant, cfg.disturbance.plant_overrides)  # validates
        if name == "stationary":
            assert cfg.disturbance.random_walk is False
        if name == "no_mismatch":
            assert cfg.disturbance.plant_overrides == {}
        if name == "mismatch_ks":
            assert cfg.disturbance.plant_overrides == {"k_s": 196.79}
        if name == "large_offset":
            assert cfg.disturbance.offset == (-40.0, 0.0)


# ------------------------------------------------------------------------------- plant


def _rhs_numpy(x, u, d, p):
    """Independent transcription of the model (hours; I_eff = I + d_I, mu_m (1 + d_mu/100))."""
    cx, cn, cq = x
    light = u[0] + d[0]
    mu_m = p.mu_m * (1 + d[1] / 100) if len(d) > 1 else p.mu_m
    mu = mu_m * light / (light + p.k_s + light**2 / p.k_i) * cn / (cn + p.K_N)
    return np.array(
        [
            mu * cx - p.mu_d * cx,
            -p.Y_NX * mu * cx + u[1],
            p.k_m * light / (light + p.k_sq + light**2 / p.k_iq) * cx - p.k_d * cq / (cn + p.K_Nq),
        ]
    )


@pytest.mark.parametrize("mu_d, growth", [(0.0, True), (0.001, True), (0.0, False)])
def test_rhs_matches_independent_transcription(mu_d, growth):
    p = PhotoProductionConfig(mu_d=mu_d, k_s=190.0, growth_disturbance=growth)
    plant = make_photo_production(p)
    assert plant.nd == (2 if growth else 1)
    rng = np.random.default_rng(0)
    for _ in range(30):
        x = np.array([rng.uniform(0.5, 20), rng.uniform(0, 800), rng.uniform(0, 0.2)])
        u = np.array([rng.uniform(120, 400), rng.uniform(0, 40)])
        d = np.array([rng.normal(-20, 10), rng.normal(0, 10)])[: plant.nd]
        got = np.asarray(plant.rhs(x, u, d)).ravel()
        np.testing.assert_allclose(got, _rhs_numpy(x, u, d, p), rtol=1e-12, atol=1e-15)


def test_nitrate_balance_and_optimal_lights():
    p = PhotoProductionConfig()
    plant = make_photo_production(p)
    x = np.array([3.0, 400.0, 0.02])
    f = np.asarray(plant.rhs(x, [250.0, 7.0], [0.0, 0.0])).ravel()
    assert f[1] == pytest.approx(-p.Y_NX * f[0] + 7.0, rel=1e-12)  # mu_d = 0
    # the light optima of growth and product formation are sqrt(k_s k_i) and sqrt(k_sq k_iq)
    # (282 and 137 µmol/(m² s), del Rio-Chanona et al. 2015)
    lights = np.linspace(120, 400, 2801)
    growth = [np.asarray(plant.rhs(x, [i, 0.0], [0.0, 0.0]))[0, 0] for i in lights]
    assert lights[int(np.argmax(growth))] == pytest.approx(np.sqrt(p.k_s * p.k_i), abs=0.1)
    assert np.sqrt(p.k_sq * p.k_iq) == pytest.approx(137.1, abs=0.1)
    # a light offset acts like a change of I
    f_d = np.asarray(plant.rhs(x, [250.0, 7.0], [-20.0, 0.0])).ravel()
    np.testing.assert_allclose(f_d, np.asarray(plant.rhs(x, [230.0, 7.0], [0.0, 0.0])).ravel())
    # a growth-rate deviation scales growth (and the nitrate uptake), not product formation
    f_mu = np.asarray(plant.rhs(x, [250.0, 7.0], [0.0, -10.0])).ravel()
    assert f_mu[0] == pytest.approx(0.9 * f[0], rel=1e-12)
    assert f_mu[1] - 7.0 == pytest.approx(0.9 * (f[1] - 7.0), rel=1e-12)
    assert f_mu[2] == pytest.approx(f[2], rel=1e-12)


def test_plant_interface_choices():
    plant = make_photo_production(PhotoProductionConfig())
    assert (plant.nx, plant.nu, plant.nd) == (3, 2, 2)
    assert plant.disturbance_names == ("d", "d_mu")
    assert plant.state_names == ("c_x", "c_N", "c_q") and plant.input_names == ("I", "F_N")
    assert plant.online_outputs == (0, 1) and plant.quality_outputs == (0, 2)
    assert plant.tracked_state == "c_x" and plant.product_state == "c_q"
    np.testing.assert_array_equal(plant.input_scales, [28.0, 4.0])
    assert plant.track_unit == 0.5 and plant.product_unit == 0.005
    assert plant.label("I") == "light intensity I (µmol/(m² s))"
    assert plant.label("d_mu") == "growth-rate deviation d_mu (%)"
    obj = plant.objective
    assert obj.linear_weights()[0] < 0 and np.all(obj.input_weights(2) > 0)  # strictly convex
    assert plant.product_setpoint() == 0.0 and obj.terminal_weights == (0.0,)
    # the objective is -c_q(T_f) + k_I Σ I² + k_F Σ F²
    U = np.tile([200.0, 10.0], (12, 1))
    J = obj.value(np.array([10.0, 100.0, 0.1]), U)
    assert J == pytest.approx(-0.1 + 12 * (3.125e-10 * 200**2 + 3.125e-8 * 10**2))


def test_path_constraint_values_and_jacobians():
    plant = make_photo_production(PhotoProductionConfig())
    path = plant.constraints
    assert path is plant.path and path.names == ("c_q/c_x", "c_N")
    np.testing.assert_array_equal(path.ub, [0.011, 800.0])
    assert np.all(np.isneginf(path.lb))
    # the informer measures each row in its bound and keeps the back-offs from it
    np.testing.assert_array_equal(path.scales, [0.011, 800.0])
    np.testing.assert_array_equal(path.backoffs, [5.5e-5, 50.0])
    X = np.array([[2.0, 500.0, 0.01], [4.0, 810.0, 0.05], [10.0, 100.0, 0.1]])
    H = path.value(X)
    np.testing.assert_allclose(H, np.c_[X[:, 2] / X[:, 0], X[:, 1]], rtol=1e-14)
    J = path.jacobian(X)
    assert J.shape == (3, 2, 3)
    for k, (cx, _cn, cq) in enumerate(X):
        np.testing.assert_allclose(J[k, 0], [-cq / cx**2, 0.0, 1 / cx], rtol=1e-14)
        np.testing.assert_allclose(J[k, 1], [0.0, 1.0, 0.0])
    # (1, ratio 0.0125) and (1, c_N 810) are out; (2, ratio 0.01) and the rest are in
    assert path.violations(X) == 2
    # finite-difference check of the ratio's Jacobian at a generic point
    x = np.array([3.0, 400.0, 0.02])
    fd = np.array(
        [(path.value(x + e)[0, 0] - path.value(x - e)[0, 0]) / 2e-6 for e in np.eye(3) * 1e-6]
    )
    np.testing.assert_allclose(path.jacobian(x)[0, 0], fd, rtol=1e-6)


# ------------------------------------------------------------------------------- simulator


def test_batch_matches_solve_ivp():
    cfg = config("photo")
    plant = stages.model_plant(cfg)
    sim = Simulator(plant, cfg.dt, cfg.time.steps, cfg.time.rk4_substeps)
    rng = np.random.default_rng(1)
    N = cfg.time.steps
    U = np.c_[rng.uniform(120, 400, N), rng.uniform(0, 40, N)]
    D = np.c_[rng.normal(-20.0, 5.0, N), rng.normal(0.0, 5.0, N)]
    X = sim.rollout(U, D)
    x = plant.x0.copy()
    ref = [x]
    for t in range(N):  # piecewise-constant input: integrate interval by interval
        sol = solve_ivp(
            lambda _t, y, u=U[t], d=D[t]: np.asarray(plant.rhs(y, u, d)).ravel(),
            (0, cfg.dt),
            x,
            method="LSODA",
            rtol=1e-11,
            atol=1e-13,
        )
        x = sol.y[:, -1]
        ref.append(x)
    ref = np.array(ref)
    assert np.max(np.abs(X - ref) / np.abs(ref).max(axis=0)) < 1e-6  # 1.6e-7 seen


def test_step_batched_and_rollout_agree_with_single_steps():
    cfg = config(QUICK)
    plant = stages.model_plant(cfg)
    sim = stages.make_simulator(cfg, plant)
    rng = np.random.default_rng(2)
    B = 5
    X = np.tile(plant.x0, (B, 1)) + rng.uniform(0, 1, (B, 3)) * [1.0, 100.0, 0.01]
    U = np.c_[rng.uniform(120, 400, B), rng.uniform(0, 40, B)]
    D = rng.normal(0, 5, (B, 2))
    got = sim.step_batched(X, U, D)
    for b in range(B):
        np.testing.assert_allclose(got[b], sim.step(X[b], U[b], D[b]), rtol=1e-14)


# ------------------------------------------------------------------------------- RTO


@pytest.fixture(scope="module")
def photo_rto():
    cfg, rto, _ltv, plant, _model = rto_ltv(QUICK)
    return cfg, rto, plant


def test_rto_solves_within_bounds_and_path_constraints(photo_rto):
    cfg, rto, plant = photo_rto
    assert rto.summary["status"] == "Solve_Succeeded"
    x, u = stages.nominal_from_tables(plant, rto.tables)
    assert np.all(u >= plant.u_lb - 1e-8) and np.all(u <= plant.u_ub + 1e-8)
    assert plant.constraints.violations(x[1:], 1e-9) == 0
    H = plant.constraints.value(x[1:])
    # both path constraints are active somewhere: the ratio at batch end, nitrate early on
    assert H[-1, 0] == pytest.approx(cfg.plant.ratio_max, rel=1e-6)
    assert H[:, 1].max() == pytest.approx(cfg.plant.cN_max, rel=1e-6)
    sim = stages.make_simulator(cfg, plant)
    np.testing.assert_allclose(sim.rollout(u), x, rtol=1e-7, atol=1e-9)
    assert abs(plant.objective.value(x[-1], u) - rto.summary["objective"]) < 1e-10
    assert rto.summary["product_final"] == pytest.approx(x[-1, 2])
    assert 0.19 < rto.summary["product_final"] < 0.2  # docs/photo.md: 0.1938 g/L


def test_rto_beats_every_feasible_constant_policy(photo_rto):
    cfg, rto, plant = photo_rto
    sim = stages.make_simulator(cfg, plant)
    feasible, best = 0, np.inf
    for I_ in np.linspace(120.0, 400.0, 8):
        for F in np.linspace(0.0, 40.0, 9):
            u = np.tile([I_, F], (cfg.time.steps, 1))
            X = sim.rollout(u)
            if plant.constraints.violations(X[1:]):
                continue
            feasible += 1
            J = plant.objective.value(X[-1], u)
            best = min(best, J)
            assert rto.summary["objective"] <= J + 1e-12
    assert feasible >= 5
    assert rto.summary["objective"] < 1.5 * best  # a clearly better (more negative) optimum


# ------------------------------------------------------------------------------- LTV


def test_jacobians_match_central_finite_differences():
    cfg, _rto, _ltv, plant, model = rto_ltv(QUICK)
    sim = stages.make_simulator(cfg, plant)
    for t in (0, 3, 6, 11):
        x, u = model.x_nom[t], model.u_nom[t]
        for j in range(3):
            h = 1e-6 * max(1.0, abs(x[j]))
            e = np.zeros(3)
            e[j] = h
            fd = (sim.step(x + e, u, [0.0, 0.0]) - sim.step(x - e, u, [0.0, 0.0])) / (2 * h)
            np.testing.assert_allclose(model.A[t][:, j], fd, rtol=1e-5, atol=1e-8)
        for i, h in enumerate((1e-3, 1e-4)):  # I ~ 10², F_N ~ 10¹
            e = np.zeros(2)
            e[i] = h
            fd_u = (sim.step(x, u + e, [0.0, 0.0]) - sim.step(x, u - e, [0.0, 0.0])) / (2 * h)
            np.testing.assert_allclose(model.B_u[t][:, i], fd_u, rtol=1e-5, atol=1e-10)
        for i, e in enumerate(np.eye(2) * 1e-3):
            fd_d = (sim.step(x, u, e) - sim.step(x, u, -e)) / 2e-3
            np.testing.assert_allclose(model.B_d[t][:, i], fd_d, rtol=1e-5, atol=1e-10)
    # the light offset and the light intensity enter alike: B_d[:, d] = B_u[:, I]
    np.testing.assert_allclose(model.B_d[:, :, 0], model.B_u[:, :, 0], rtol=1e-12)
    # the growth-rate deviation moves biomass and nitrate in the ratio of the yield
    np.testing.assert_allclose(model.B_d[0, 1, 1], -cfg.plant.Y_NX * model.B_d[0, 0, 1], rtol=1e-9)


def test_lifted_prediction_equals_step_by_step_propagation():
    cfg, _rto, _ltv, plant, model = rto_ltv(QUICK)
    A, B_u, B_d = linearize_step(stages.make_simulator(cfg, plant), model.x_nom, model.u_nom)
    np.testing.assert_array_equal(A, model.A)
    np.testing.assert_array_equal(B_u, model.B_u)
    np.testing.assert_array_equal(B_d, model.B_d)
    rng = np.random.default_rng(3)
    N = model.N
    du, d, dx0 = rng.normal(size=(N, 2)), rng.normal(size=(N, 2)), rng.normal(size=3)
    lifted = model.predict(du, d, dx0)
    rec = propagate_ltv(model.A, model.B_u, model.B_d, du, d, dx0)
    np.testing.assert_allclose(lifted, rec, rtol=1e-10, atol=1e-12 * np.abs(rec).max())
    assert model.Psi_u.shape == (N * 3, N * 2)
    np.testing.assert_array_equal(model.F, np.eye(3)[[0, 1]])
    np.testing.assert_array_equal(model.C, np.eye(3)[[0, 2]])


def test_lifted_model_predicts_the_plant_response():
    _cfg, _rto, ltv, _plant, _model = rto_ltv(QUICK)
    v = ltv.tables["validation"]
    assert list(v["state"]) == ["c_x", "c_N", "c_q"]
    assert np.all(np.isfinite(v["rel_error"])) and v["rel_error"].max() < 0.05
    assert ltv.metrics["rel_error_max"] == pytest.approx(v["rel_error"].max())


def test_nominal_observations_lie_in_the_unit_box():
    cfg, rto, _ltv, plant, _model = rto_ltv(QUICK)
    x, _u = stages.nominal_from_tables(plant, rto.tables)
    obs = (x - plant.obs_center) / plant.obs_half_range
    assert np.all(obs >= -1.0) and np.all(obs <= 1.0)
    assert cfg.plant.kind == "photo_production"
