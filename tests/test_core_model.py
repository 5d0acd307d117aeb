"""Core model layer: config, plant, simulator, RTO (Eq. 56), LTV (Eqs. 1-6)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ilcirl_core import stages
from ilcirl_core.config import ConfigError, ExperimentConfig, config_from_dict, load_config
from ilcirl_core.ltv import (
    identify_ltv_from_data,
    lift,
    linearize_step,
    propagate_ltv,
)
from ilcirl_core.plants.batch_reactor import make_batch_reactor
from ilcirl_core.rto import RTOError, solve_rto
from ilcirl_core.simulate import Simulator
from tests.helpers import ROOT, config, rto_ltv

# ------------------------------------------------------------------------------- config


def test_paper_yaml_holds_the_papers_constants():
    cfg = load_config(ROOT / "configs" / "paper.yaml")
    r = cfg.plant
    assert (r.alpha1, r.alpha2, r.E1, r.E2, r.R) == (4000.0, 6.2e5, 5000.0, 10000.0, 2.0)
    assert (r.lambda1, r.lambda2, r.Cp, r.CJ, r.rho, r.rhoJ) == (
        -1.8e5,
        -2.25e5,
        1000,
        1000,
        0.8,
        0.8,
    )
    assert (r.V, r.VJ, r.Ao, r.how) == (1200.0, 1200.0, 525.0, 10850.0)
    assert r.x0 == (1.0, 0.0, 323.0, 323.0)  # Eq. 53
    assert (r.F_min, r.F_max, r.T_min, r.T_max) == (0, 10, 298, 378)  # Eqs. 54-55
    assert (cfg.time.horizon, cfg.time.steps) == (1.0, 40)
    assert abs(cfg.dt * 60 - 1.5) < 1e-12  # 1.5 min
    assert (r.CB_sp, r.flow_cost, r.terminal_weight) == (0.58, 0.05, 1200)  # Eq. 56
    d = cfg.disturbance
    assert r.TJ0_nominal + d.offset == 318  # Section 4.2: cooling water at 318 K
    assert (d.v, d.w, d.m, d.n, d.spec) == (0.3, 0.4, 0.06, 0.005, "variance")
    p = cfg.ppo  # Table 2
    assert (
        p.critic_lr,
        p.actor_lr,
        p.n_epochs,
        p.gamma,
        p.ent_coef,
        p.batch_size,
        p.n_steps,
        p.clip_range,
    ) == (1e-4, 5e-5, 10, 0.99, 0.02, 64, 2048, 0.2)
    assert cfg.online.episodes == 1000  # K


def test_quick_yaml_has_the_same_physics():
    paper, quick = config("paper"), config("quick")
    for section in ("plant", "time", "rto", "disturbance"):
        assert getattr(paper, section) == getattr(quick, section)
    assert quick.ilc.batches < paper.ilc.batches


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ("ilc.batches=0", "'ilc.batches' = 0: Input should be greater than or equal to 1"),
        ("disturbance.spec=sigma", "'disturbance.spec' = 'sigma'"),
        ("plant.T_min=400", "T_min=400.0 must be below T_max=378.0"),
        (
            "disturbance.plant_overrides.kinetics=1.1",
            "disturbance.plant_overrides ['kinetics']: ['kinetics'] are not fields",
        ),
        ("disturbance.plant_overrides.kinetics_scale=3", "kinetics_scale"),
        ("ppo.gamma=1.5", "'ppo.gamma' = 1.5: Input should be less than or equal to 1"),
        ("ppo.batch_size=1000", "batch_size=1000 must not exceed n_steps=120, the experience"),
        ("ilc.bathces=3", "'ilc.bathces' = 3: not a field; the fields of 'ilc' are ['P0_off"),
        ("ilcc.batches=3", "'ilcc': not a section; the sections are ['disturbance', 'explo"),
        # inside the plant section the path is the file's (pydantic adds the kind's tag)
        ("plant.Vol=2", "'plant.Vol' = 2: not a field; the fields of 'plant' (kind 'batch_re"),
        ("plant.V=abc", "'plant.V' = 'abc': Input should be a valid number"),
        # the stages group rows by seed: a repeated one would merge two runs into one group
        ("online.seeds=[3, 0, 3]", "'online.seeds' = [3, 0, 3]: Value error, [3] given more than"),
        ("plant.x0=[1.0]", "'plant.x0' = [1.0]: 1 value given, 4 needed"),
        ("time.horizon=[1.0, 2.0]", "'time.horizon' = [1.0, 2.0]: Input should be a valid number"),
        ("exploration.log_stds=[-1, -1.0]", "[-1.0] given more than once"),
        (
            "online.seeds=0",
            "'online.seeds' = 0: Input should be a valid tuple; give a list, e.g. [0]",
        ),
    ],
)
def test_bad_values_name_field_value_and_range(override, needle):
    with pytest.raises(ConfigError) as err:
        load_config(ROOT / "configs" / "quick.yaml", [override])
    assert needle in str(err.value)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        (  # one value for all components: the number's error, and that a list would do
            "disturbance.v=abc",
            "config field 'disturbance.v' = 'abc': Input should be a valid number, unable to "
            "parse string as a number (or a list: one value per component)",
        ),
        ("disturbance.v={a: 1}", "'disturbance.v': Input should be a valid number (or a list"),
        (  # one per component: the item's error, by its place in the list
            "disturbance.m=[0.06, abc]",
            "config field 'disturbance.m.1' = 'abc': Input should be a valid number, unable to "
            "parse string as a number",
        ),
        ("ilc.P0_scale=[25.0, -1.0]", "'ilc.P0_scale' = [25.0, -1.0]: Value error, item 1 is -1.0"),
        ("disturbance.v=[0.3, -0.00001]", "'disturbance.v' = [0.3, -1e-05]: Value error, item 1"),
        ("ilc.P0_scale=0", "'ilc.P0_scale' = 0: Value error, must be > 0"),
        ("ltv.sigma_d=-1", "'ltv.sigma_d' = -1: Value error, must be >= 0"),
        ("ilc.P0_offset_scale=[-1.0]", "item 0 is -1.0; each value must be >= 0"),
        ("ltv.sigma_u=abc", "'ltv.sigma_u' = 'abc': Input should be a valid number, unable"),
        ("disturbance.m=[0.06, nan]", "'disturbance.m.1' = 'nan': must be a finite number"),
    ],
)
def test_a_value_or_one_per_component_says_what_is_wrong_once(override, message):
    with pytest.raises(ConfigError) as err:
        load_config(ROOT / "configs" / "quick.yaml", [override])
    text = str(err.value)
    assert message in text
    assert text.startswith("invalid configuration: config field")  # one problem, not two
    assert "float" not in text  # no member of the union in the field's name


def test_a_bad_value_names_the_file_it_came_from_and_the_overrides(tmp_path):
    mine = tmp_path / "mine.yaml"
    mine.write_text("ppo:\n  batch_size: -3\n")
    with pytest.raises(ConfigError) as err:
        load_config(mine)
    assert str(err.value).endswith(f"(in config file {str(mine)!r})")
    assert "'ppo.batch_size' = -3" in str(err.value)
    with pytest.raises(ConfigError) as err:
        load_config(ROOT / "configs" / "quick.yaml", ["ilc.batches=3", "ppo.batch_size=1"])
    assert str(err.value).endswith("with the overrides ilc.batches=3, ppo.batch_size=1)")


def test_override_parsing_and_missing_file(tmp_path):
    cfg = load_config(ROOT / "configs" / "quick.yaml", ["ilc.batches=3", "online.seeds=[1, 2]"])
    assert cfg.ilc.batches == 3 and cfg.online.seeds == (1, 2)
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.yaml")
    with pytest.raises(ConfigError, match="not of the form"):
        load_config(ROOT / "configs" / "quick.yaml", ["ilc.batches"])


def test_a_key_given_twice_is_refused_and_a_missing_config_names_the_shipped_ones(tmp_path):
    twice = tmp_path / "twice.yaml"
    twice.write_text("ilc: {batches: 5, mode: b2b}\ntime: {steps: 40}\nilc: {batches: 3}\n")
    with pytest.raises(ConfigError, match=r"the key 'ilc' is given twice \(first on line 1\)"):
        load_config(twice)
    nested = tmp_path / "nested.yaml"
    nested.write_text("ilc:\n  batches: 5\n  batches: 3\n")
    with pytest.raises(ConfigError, match="the key 'batches' is given twice"):
        load_config(nested)
    merged = tmp_path / "merged.yaml"  # a YAML merge is not a key given twice
    merged.write_text("ilc:\n  <<: {batches: 5, mode: b2b}\n  batches: 3\n")
    assert (load_config(merged).ilc.batches, load_config(merged).ilc.mode) == (3, "b2b")
    unhashable = tmp_path / "unhashable.yaml"
    unhashable.write_text("? [a, b]\n: 1\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(unhashable)
    with pytest.raises(ConfigError, match=r"did you mean .*configs/quick.yaml'\?"):
        load_config(tmp_path / "quick")
    with pytest.raises(ConfigError, match=r"the configs shipped are \[.*'paper.yaml'"):
        load_config(tmp_path / "nope.yaml")


def test_a_config_file_without_a_name_is_named_after_its_file(tmp_path):
    (tmp_path / "my reactor+v2.yaml").write_text("seed: 3\n")
    assert load_config(tmp_path / "my reactor+v2.yaml").name == "my reactor_v2"
    assert load_config(tmp_path / "my reactor+v2.yaml", ["name=other"]).name == "other"
    (tmp_path / "+++.yml").write_text("seed: 3\n")
    assert load_config(tmp_path / "+++.yml").name == "config"
    # a name in the file is kept; a dict without one still gets the model's default
    (tmp_path / "named.yaml").write_text("name: given\n")
    assert load_config(tmp_path / "named.yaml").name == "given"
    assert config_from_dict({}).name == ExperimentConfig().name


def test_config_is_frozen_and_hash_tracks_values():
    a, b = ExperimentConfig(), config_from_dict({"ilc": {"batches": 7}})
    with pytest.raises(Exception, match="frozen"):
        a.seed = 3  # type: ignore[misc]
    assert a.config_hash() != b.config_hash()
    assert a.config_hash() == ExperimentConfig().config_hash()


def test_core_imports_neither_prefect_nor_mlflow():
    """Every module of ilcirl_core, imported in a fresh process, pulls in neither."""
    code = (
        "import importlib, pkgutil, sys, ilcirl_core\n"
        "names = [m.name for m in pkgutil.walk_packages(ilcirl_core.__path__, 'ilcirl_core.')]\n"
        "for n in names: importlib.import_module(n)\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('prefect', 'mlflow')]\n"
        "print(len(names), bad); sys.exit(1 if bad or len(names) < 20 else 0)"
    )
    _exits_cleanly_in_a_fresh_process(code)


def _exits_cleanly_in_a_fresh_process(code: str) -> None:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_comparing_and_finding_a_registered_controller_need_no_torch():
    """The compare stage and the lean controller's registry check (a store hit of online)
    import neither torch nor SB3: a run that computes only those does not pay for them."""
    code = (
        "import sys\n"
        "from ilcirl_core.stages import run_compare\n"
        "from tasks.controller_model import log_controller, registered_version\n"
        "import tasks.compare, tasks.online\n"
        "bad = [m for m in ('torch', 'stable_baselines3') if m in sys.modules]\n"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    _exits_cleanly_in_a_fresh_process(code)


# ------------------------------------------------------------------------------- plant


def _rhs_numpy(x, F, d, r):
    """Independent numpy transcription of Eqs. 46-52 (hours, F in L/s, d in K)."""
    CA, CB, T, TJ = x
    k1 = r.alpha1 * np.exp(-r.E1 / (r.R * T))
    k2 = r.alpha2 * np.exp(-r.E2 / (r.R * T))
    QJ = r.how * 60 * r.Ao * (T - TJ)
    sign = -1.0 if r.second_reaction_heat == "as_printed" else 1.0
    dT = (
        (-r.lambda1) / (r.rho * r.Cp) * k1 * CA**2
        + sign * (-r.lambda2) / (r.rho * r.Cp) * k2 * CB
        - QJ / (r.V * r.rho * r.Cp)
    )
    dTJ = F * 3600 / r.VJ * (r.TJ0_nominal + d - TJ) + QJ / (r.CJ * r.VJ * r.rhoJ)
    return np.array([-k1 * CA**2, k1 * CA**2 - k2 * CB, dT, dTJ])


@pytest.mark.parametrize("sign", ["as_printed", "release"])
def test_reactor_rhs_matches_independent_transcription(sign):
    cfg = config_from_dict({"plant": {"second_reaction_heat": sign}})
    plant = make_batch_reactor(cfg.plant)
    rng = np.random.default_rng(0)
    for _ in range(20):
        x = np.array(
            [rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(300, 370), rng.uniform(300, 370)]
        )
        F, d = rng.uniform(0, 10), rng.normal(0, 3)
        got = np.asarray(plant.rhs(x, [F], [d])).ravel()
        np.testing.assert_allclose(got, _rhs_numpy(x, F, d, cfg.plant), rtol=1e-12)


def test_mass_balance_of_the_kinetics():
    # A -> B -> C: d(C_A + C_B)/dt = -k2 C_B (what leaves to C), for any state
    cfg = ExperimentConfig()
    r = cfg.plant
    plant = make_batch_reactor(cfg.plant)
    x = np.array([0.6, 0.3, 350.0, 345.0])
    f = np.asarray(plant.rhs(x, [1.0], [0.0])).ravel()
    k2 = r.alpha2 * np.exp(-r.E2 / (r.R * 350.0))
    assert abs(f[0] + f[1] + k2 * 0.3) < 1e-12


def test_plant_interface_rejects_inconsistent_shapes():
    plant = make_batch_reactor(ExperimentConfig().plant)
    from dataclasses import replace

    with pytest.raises(ValueError, match="x0 has shape"):
        replace(plant, x0=np.zeros(3))
    with pytest.raises(ValueError, match="online_outputs"):
        replace(plant, online_outputs=(2, 7))


# ------------------------------------------------------------------------------- simulator


def test_batch_matches_solve_ivp_to_1e6():
    cfg = config("paper")
    plant = make_batch_reactor(cfg.plant)
    sim = Simulator(plant, cfg.dt, cfg.time.steps, cfg.time.rk4_substeps)
    rng = np.random.default_rng(1)
    U = rng.uniform(0.0, 2.0, cfg.time.steps)
    D = rng.normal(-5.0, 1.0, cfg.time.steps)
    X = sim.rollout(U, D)
    x = plant.x0.copy()
    ref = [x]
    for t in range(cfg.time.steps):  # piecewise-constant input: integrate interval by interval
        sol = solve_ivp(
            lambda _t, y, u=U[t], d=D[t]: np.asarray(plant.rhs(y, [u], [d])).ravel(),
            (0, cfg.dt),
            x,
            method="LSODA",
            rtol=1e-10,
            atol=1e-12,
        )
        x = sol.y[:, -1]
        ref.append(x)
    ref = np.array(ref)
    assert np.max(np.abs(X - ref) / np.abs(ref).max(axis=0)) < 1e-6


def test_step_batched_and_rollout_agree_with_single_steps():
    cfg = config("paper")
    plant = make_batch_reactor(cfg.plant)
    sim = Simulator(plant, cfg.dt, cfg.time.steps, cfg.time.rk4_substeps)
    rng = np.random.default_rng(2)
    B = 7
    X = np.tile(plant.x0, (B, 1)) + rng.normal(0, [0.01, 0.01, 1, 1], (B, 4))
    U, D = rng.uniform(0, 3, (B, 1)), rng.normal(0, 2, (B, 1))
    got = sim.step_batched(X, U, D)
    for b in range(B):
        np.testing.assert_allclose(got[b], sim.step(X[b], U[b], D[b]), rtol=1e-14)
    u = rng.uniform(0, 2, cfg.time.steps)
    xs = [plant.x0]
    for t in range(cfg.time.steps):
        xs.append(sim.step(xs[-1], u[t], 0.0))
    np.testing.assert_allclose(sim.rollout(u), np.array(xs), rtol=1e-13)


# ------------------------------------------------------------------------------- RTO


@pytest.fixture(scope="module")
def paper_rto():
    cfg, rto, _ltv, plant, _model = rto_ltv("paper")
    return cfg, rto, plant


def test_rto_solves_within_bounds_and_resimulates(paper_rto):
    cfg, rto, plant = paper_rto
    assert rto.summary["status"] == "Solve_Succeeded"
    x, u = stages.nominal_from_tables(plant, rto.tables)
    assert np.all(u >= cfg.plant.F_min - 1e-8) and np.all(u <= cfg.plant.F_max + 1e-8)
    assert np.all(x[:, 2] >= cfg.plant.T_min - 1e-6) and np.all(x[:, 2] <= cfg.plant.T_max + 1e-6)
    sim = stages.make_simulator(cfg, plant)
    np.testing.assert_allclose(sim.rollout(u), x, rtol=1e-7, atol=1e-9)
    assert abs(plant.objective.value(x[-1], u) - rto.summary["objective"]) < 1e-8


def test_rto_beats_every_feasible_constant_flow(paper_rto):
    cfg, rto, plant = paper_rto
    sim = stages.make_simulator(cfg, plant)
    feasible = 0
    for F in np.linspace(0.0, 10.0, 41):
        u = np.full(cfg.time.steps, F)
        X = sim.rollout(u)
        if X[:, 2].max() > cfg.plant.T_max or X[:, 2].min() < cfg.plant.T_min:
            continue
        feasible += 1
        assert rto.summary["objective"] <= plant.objective.value(X[-1], u) + 1e-9
    assert feasible >= 5


@pytest.mark.parametrize("name", ["paper", "photo_quick"])
def test_rto_on_the_mx_graph_finds_the_expanded_graphs_optimum(name):
    """Solved on CasADi's MX graph (``expand=False``, 17x faster on the reactor) the RTO
    reaches the optimum of the expanded SX form, iterate for iterate; the stage keeps the
    expanded form, the one its stored artifacts were computed with, bit for bit."""
    cfg = config(name)
    plant = stages.model_plant(cfg)
    sim = stages.make_simulator(cfg, plant)
    sx = solve_rto(plant, sim, tol=cfg.rto.tol, max_iter=cfg.rto.max_iter)
    mx = solve_rto(plant, sim, tol=cfg.rto.tol, max_iter=cfg.rto.max_iter, expand=False)
    assert mx.iterations == sx.iterations
    np.testing.assert_allclose(mx.u, sx.u, rtol=0, atol=1e-9)
    np.testing.assert_allclose(mx.x, sx.x, rtol=1e-9, atol=1e-9)
    assert abs(mx.objective - sx.objective) <= 1e-9 * max(1.0, abs(sx.objective))
    _x, u = stages.nominal_from_tables(plant, stages.run_rto(cfg).tables)
    assert np.array_equal(u, sx.u)


def test_rto_failure_raises_with_ipopt_status():
    cfg = config_from_dict({"plant": {"T_max": 324.0}})  # cannot hold T below 324 K
    plant = make_batch_reactor(cfg.plant)
    sim = Simulator(plant, cfg.dt, cfg.time.steps, 10)
    with pytest.raises(RTOError) as err:
        solve_rto(plant, sim, max_iter=200)
    assert err.value.status not in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert err.value.status in str(err.value)
    cfg2 = ExperimentConfig()
    plant2 = make_batch_reactor(cfg2.plant)
    with pytest.raises(RTOError, match="Maximum_Iterations_Exceeded"):
        solve_rto(plant2, Simulator(plant2, cfg2.dt, cfg2.time.steps, 10), max_iter=2)


# ------------------------------------------------------------------------------- LTV


def test_jacobians_match_central_finite_differences():
    cfg, _rto, _ltv, plant, model = rto_ltv("paper")
    sim = stages.make_simulator(cfg, plant)
    for t in (0, 7, 25, 39):
        x, u = model.x_nom[t], model.u_nom[t]
        for j in range(4):
            h = 1e-6 * max(1.0, abs(x[j]))
            e = np.zeros(4)
            e[j] = h
            fd = (sim.step(x + e, u, 0.0) - sim.step(x - e, u, 0.0)) / (2 * h)
            np.testing.assert_allclose(model.A[t][:, j], fd, rtol=1e-5, atol=1e-8)
        h = 1e-6
        fd_u = (sim.step(x, u + h, 0.0) - sim.step(x, u - h, 0.0)) / (2 * h)
        hd = 1e-3  # K: a smaller step drowns in round-off of T ≈ 350 K
        fd_d = (sim.step(x, u, hd) - sim.step(x, u, -hd)) / (2 * hd)
        np.testing.assert_allclose(model.B_u[t][:, 0], fd_u, rtol=1e-5, atol=1e-9)
        np.testing.assert_allclose(model.B_d[t][:, 0], fd_d, rtol=1e-5, atol=1e-9)


def test_lifted_prediction_equals_step_by_step_propagation():
    _cfg, _rto, _ltv, _plant, model = rto_ltv("paper")
    rng = np.random.default_rng(3)
    du, d, dx0 = rng.normal(size=(40, 1)), rng.normal(size=(40, 1)), rng.normal(size=4)
    lifted = model.predict(du, d, dx0)
    rec = propagate_ltv(model.A, model.B_u, model.B_d, du, d, dx0)
    np.testing.assert_allclose(lifted, rec, rtol=1e-10, atol=1e-12 * np.abs(rec).max())
    # structure of Eq. 5: block lower-triangular, B_u(j) on the first sub-block diagonal
    nx = model.nx
    for j in (0, 10, 39):
        assert np.all(model.Psi_u[: j * nx, j] == 0)
        np.testing.assert_array_equal(model.Psi_u[j * nx : (j + 1) * nx, j], model.B_u[j][:, 0])
    np.testing.assert_array_equal(model.Gamma[:, -nx:], model.C)


def test_identification_recovers_matrices_from_ltv_data():
    _cfg, _rto, _ltv, _plant, model = rto_ltv("paper")
    rng = np.random.default_rng(4)
    M = 12
    dX = np.zeros((M, 41, 4))
    dU, D = rng.normal(size=(M, 40, 1)), rng.normal(size=(M, 40, 1))
    dX[:, 0] = rng.normal(size=(M, 4)) * [1e-2, 1e-2, 1, 1]
    for b in range(M):
        dX[b, 1:] = propagate_ltv(model.A, model.B_u, model.B_d, dU[b], D[b], dX[b, 0])
    A, Bu, Bd = identify_ltv_from_data(dX, dU, D)
    np.testing.assert_allclose(A, model.A, atol=1e-8 * np.abs(model.A).max())
    np.testing.assert_allclose(Bu, model.B_u, atol=1e-8 * np.abs(model.B_u).max())
    np.testing.assert_allclose(Bd, model.B_d, atol=1e-8 * np.abs(model.B_d).max())
    with pytest.raises(ValueError, match="excite rank"):
        identify_ltv_from_data(dX[:3], dU[:3], D[:3])


def test_identification_from_small_nonlinear_perturbations():
    cfg, _rto, _ltv, plant, model = rto_ltv("paper")
    sim = stages.make_simulator(cfg, plant)
    rng = np.random.default_rng(5)
    M, eps = 16, 1e-4
    dX = np.zeros((M, 41, 4))
    dU, D = eps * rng.normal(size=(M, 40, 1)), eps * rng.normal(size=(M, 40, 1))
    for b in range(M):
        x0 = model.x_nom[0] + eps * rng.normal(size=4) * [1e-2, 1e-2, 1, 1]
        X = sim.rollout(model.u_nom + dU[b], D[b], x0=x0)
        dX[b] = X - model.x_nom
    _A, Bu, _ = identify_ltv_from_data(dX, dU, D)
    rel = np.linalg.norm(Bu - model.B_u) / np.linalg.norm(model.B_u)
    assert rel < 1e-2


def test_lifted_model_predicts_the_plant_response():
    _cfg, _rto, ltv, _plant, _model = rto_ltv("paper")
    v = ltv.tables["validation"]
    assert list(v["state"]) == ["C_A", "C_B", "T", "T_J"]
    assert np.all(np.isfinite(v["rel_error"])) and v["rel_error"].max() < 0.2
    assert ltv.metrics["rel_error_max"] == pytest.approx(v["rel_error"].max())


def test_linearize_and_lift_round_trip_through_tables():
    cfg, _rto, _ltv, plant, model = rto_ltv("paper")
    sim = stages.make_simulator(cfg, plant)
    A, Bu, Bd = linearize_step(sim, model.x_nom, model.u_nom)
    np.testing.assert_array_equal(A, model.A)
    Phi, Psi_u, _, _, _ = lift(A, Bu, Bd, plant.F_sel, plant.C_sel)
    np.testing.assert_array_equal(Psi_u, model.Psi_u)
    # Φ's last block is the product A(N-1)…A(0)
    prod = np.eye(4)
    for t in range(40):
        prod = A[t] @ prod
    np.testing.assert_allclose(Phi[-4:], prod, rtol=1e-10)
