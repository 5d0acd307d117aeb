"""The informer on the photo-production plant: row scales and back-offs, the chance back-off,
the batch-constant prior, the move weight around the nominal, and the ILC study's goal
(docs/photo.md, "The informer")."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ilcirl_core import metrics, stages
from ilcirl_core.ilc import HierarchicalILC
from ilcirl_core.kalman import batch_noise_covariance
from ilcirl_core.qp import ILCQP, path_rows
from tests.helpers import rto_ltv

QUICK = "photo_quick"


@pytest.fixture(scope="module")
def quick():
    cfg, rto, ltv, plant, model = rto_ltv(QUICK)
    return cfg, rto, ltv, plant, model


def test_rows_are_scaled_by_their_bounds_and_backed_off(quick):
    cfg, _rto, _ltv, plant, model = quick
    rows = path_rows(model, plant)
    p = cfg.plant
    # c_q/c_x <= 0.011 - 5.5e-5 and c_N <= 800 - 50, each in its bound
    ub = rows.ub.reshape(model.N, 2)
    np.testing.assert_allclose(ub[:, 0], (p.ratio_max - p.ratio_backoff) / p.ratio_max)
    np.testing.assert_allclose(ub[:, 1], (p.cN_max - p.cN_backoff) / p.cN_max)
    assert np.all(np.isneginf(rows.lb))
    # the nominal sits at the plant's bounds: 1.0 in these units at its active steps
    h = rows.h_nom.reshape(model.N, 2)
    assert h[:, 1].max() == pytest.approx(1.0, abs=1e-6) and h[-1, 0] == pytest.approx(1.0)
    # the plant's check keeps the bounds: the nominal has no violation, 801 mg/L has one
    assert plant.constraints.violations(model.x_nom[1:]) == 0
    X = model.x_nom[1:].copy()
    X[3, 1] = 801.0
    assert metrics.batch_metrics(np.vstack([model.x_nom[:1], X]), model.u_nom, model.x_nom, plant)[
        "violations"
    ] == pytest.approx(1.0)


def test_no_backoff_gives_the_bounds_themselves(quick):
    _cfg, _rto, _ltv, plant, model = quick
    bare = dataclasses.replace(plant, path=dataclasses.replace(plant.path, backoff=None))
    rows = path_rows(model, bare)
    np.testing.assert_allclose(rows.ub, 1.0)


def test_row_std_is_the_rows_linearized_standard_deviation(quick):
    _cfg, _rto, _ltv, plant, model = quick
    qp = ILCQP(model, plant)
    rng = np.random.default_rng(0)
    L = rng.normal(size=(model.N * model.nx, model.N * model.nx))
    P = L @ L.T
    dense = np.sqrt(np.diag(qp.rows.J @ P @ qp.rows.J.T))
    np.testing.assert_allclose(qp.row_std(P), dense, rtol=1e-12)


def test_tighten_moves_only_the_path_rows_bounds(quick):
    _cfg, _rto, _ltv, plant, model = quick
    qp = ILCQP(model, plant)
    x_hat = np.zeros(model.N * model.nx)
    u = model.u_nom.reshape(-1)
    qp.solve(x_hat, u, 3)
    lo0, hi0 = qp._lo.copy(), qp._hi.copy()
    tighten = np.full(qp.nc, 0.01)
    qp.solve(x_hat, u, 3, tighten=tighten)
    nv, nc, past = qp.nv, qp.nc, 3 * qp.rows.n_h
    np.testing.assert_array_equal(qp._lo[:nv], lo0[:nv])
    np.testing.assert_allclose(qp._hi[nv + nc + past :], hi0[nv + nc + past :] - 0.01)
    assert np.all(np.isinf(qp._hi[nv + nc : nv + nc + past]))  # the past steps stay free


def test_chance_backoff_plans_further_from_the_nitrate_bound(quick):
    cfg, _rto, _ltv, plant, model = quick
    peak = {}
    for kappa in (0.0, 2.0):
        ilc = HierarchicalILC(
            model, plant, cfg.ilc.model_copy(update={"chance_backoff": kappa}), cfg.disturbance
        )
        plan = ilc.solve(0).u
        X = model.x_nom[1:] + (ilc.kf.x_hat + model.Psi_u @ (plan.ravel() - ilc.kf.u_cur)).reshape(
            model.N, model.nx
        )
        peak[kappa] = X[:, 1].max()
    assert peak[0.0] == pytest.approx(cfg.plant.cN_max - cfg.plant.cN_backoff, abs=1e-3)
    assert peak[2.0] < peak[0.0] - 5.0  # the prior's uncertainty keeps the plan further away


def test_batch_constant_prior_is_added_to_the_white_one(quick):
    cfg, _rto, _ltv, plant, model = quick
    N, nx, nd = model.N, model.nx, plant.nd
    white = cfg.ilc.model_copy(update={"P0_offset_scale": 0.0})
    P_white = HierarchicalILC(model, plant, white, cfg.disturbance).kf.P0
    P_both = HierarchicalILC(model, plant, cfg.ilc, cfg.disturbance).kf.P0
    expected_white = cfg.ilc.P0_scale * batch_noise_covariance(
        model.Psi_d, np.eye(nd), np.zeros((nd, nd)), N
    )
    np.testing.assert_allclose(P_white, expected_white + 1e-12 * np.eye(N * nx), atol=1e-9)
    ones = np.kron(np.ones((N, N)), np.eye(nd))  # the same disturbance at every step
    np.testing.assert_allclose(
        P_both - P_white, cfg.ilc.P0_offset_scale * model.Psi_d @ ones @ model.Psi_d.T, rtol=1e-9
    )


def test_prior_per_disturbance_input_is_the_closed_form(quick):
    cfg, _rto, _ltv, plant, model = quick
    N, nx, nd = model.N, model.nx, plant.nd
    assert nd == 2  # the light's and the feed's channel
    white, offset = (25.0, 4.0), (400.0, 9.0)
    own = cfg.ilc.model_copy(update={"P0_scale": white, "P0_offset_scale": offset})
    P0 = HierarchicalILC(model, plant, own, cfg.disturbance).kf.P0
    per_step = np.kron(np.eye(N), np.diag(white))  # white over the steps, per input
    constant = np.kron(np.ones((N, N)), np.diag(offset))  # the same at every step
    expected = model.Psi_d @ (per_step + constant) @ model.Psi_d.T + 1e-12 * np.eye(N * nx)
    np.testing.assert_allclose(P0, expected, rtol=1e-10, atol=1e-12 * np.abs(expected).max())
    # one value per input, all equal, is the one value for all
    scalar = cfg.ilc.model_copy(update={"P0_scale": 25.0, "P0_offset_scale": 400.0})
    same = cfg.ilc.model_copy(update={"P0_scale": (25.0,) * nd, "P0_offset_scale": (400.0,) * nd})
    np.testing.assert_allclose(
        HierarchicalILC(model, plant, same, cfg.disturbance).kf.P0,
        HierarchicalILC(model, plant, scalar, cfg.disturbance).kf.P0,
        rtol=1e-12,
        atol=1e-14 * np.abs(expected).max(),
    )


def test_ltv_validation_takes_its_perturbations_per_input(quick):
    cfg, rto, ltv, _plant, _model = quick
    shipped = ltv.tables["validation"]

    def validation(**sigma: tuple[float, ...]):
        own = cfg.model_copy(update={"ltv": cfg.ltv.model_copy(update=sigma)})
        return stages.run_ltv(own, rto.tables).tables["validation"]

    # the same perturbations, given per input: the same draws
    assert (cfg.ltv.sigma_u, cfg.ltv.sigma_d) == (1.0, 1.0)
    assert validation(sigma_d=(1.0, 1.0)).equals(shipped)
    assert validation(sigma_u=(1.0, 1.0)).equals(shipped)
    light_only = validation(sigma_d=(1.0, 0.0))  # the feed channel unperturbed: other responses
    assert not light_only.equals(shipped)
    assert (light_only["rms_response"] > 0).all()
    assert not validation(sigma_u=(1.0, 0.0)).equals(shipped)  # one input held at nominal


@pytest.mark.parametrize("reference", ["current", "nominal"])
def test_move_weight_reference(quick, reference):
    cfg, _rto, _ltv, plant, model = quick
    ilc_cfg = cfg.ilc.model_copy(
        update={"input_move_weight": 1e3, "input_move_reference": reference, "chance_backoff": 0}
    )
    ilc = HierarchicalILC(model, plant, ilc_cfg, cfg.disturbance)
    shifted = model.u_nom + np.array([30.0, -3.0])  # a plan away from the nominal
    ilc.kf.u_cur = np.clip(shifted, plant.u_lb, plant.u_ub).reshape(-1)
    plan = ilc.solve(0).u
    target = model.u_nom if reference == "nominal" else ilc.kf.u_cur.reshape(model.N, 2)
    assert np.abs(plan - target).max() < 0.05  # a heavy weight pins the plan to its reference


def test_only_the_growth_channel_moves_the_early_biomass(quick):
    """Why the filter needs d_mu: on the nominal's first arc the light sits at the growth
    optimum, so a light offset of 20 µmol/(m² s) moves the biomass by under 5 % of what a
    10 % growth-rate deviation does; slower kinetics would be read as huge light offsets."""
    _cfg, _rto, _ltv, _plant, model = quick
    B = model.B_d
    assert np.all(np.abs(B[:5, 0, 0]) * 20 < 0.05 * np.abs(B[:5, 0, 1]) * 10)


def test_ilc_study_meets_the_goal_on_the_quick_config(quick):
    """docs/photo.md: within 10 % of the RTO's product with no violation, batch 1 on."""
    cfg, rto, ltv, _plant, _model = quick
    out = stages.run_ilc_study(cfg, rto.tables, ltv.tables)
    met = out.tables["metrics"]
    wide = met.pivot_table(index=["mode", "batch"], columns="metric", values="value")
    hier, open_loop = wide.loc["hierarchical"], wide.loc["open_loop"]
    rto_product = rto.summary["product_final"]
    assert hier["violations"].sum() == 0 and hier["fallbacks"].sum() == 0
    assert np.all(hier["product_final"].iloc[1:] >= 0.9 * rto_product)
    assert hier["product_final"].iloc[0] >= 0.8 * rto_product
    assert open_loop["violations"].min() >= 5  # the nominal inputs violate every batch
    assert set(out.tables["trajectories"].columns) >= {"I", "F_N", "d", "d_mu"}
