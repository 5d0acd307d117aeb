"""A second plant of a user's own: an isothermal fed-batch reactor with two feeds.

What ``heated_tank.py`` does not show: two inputs, two disturbance inputs in other units
than the states (percent), general path constraints (``PathConstraints`` with its own
``h(x)``, a scale and a back-off per row) and a product that is not the tracked state.
Run it as ``docs/own_plant.md`` says, with ``ILCIRL_PLANT_MODULES=fedbatch_reactor`` and
``--config docs/examples/fedbatch_reactor.yaml``.

Reactions (liquid phase, isothermal)::

    A + B -> C      r1 = k1 (1 + d_k/100) c_A c_B V    (desired, exothermic)
    2 B   -> D      r2 = k2 c_B^2 V                    (side reaction)

Two feeds: ``F_B`` (B solution at ``cB_in (1 + d_c/100)``) and ``F_A`` (A solution at
``cA_in``), L/min. The reactor starts with ``V0`` L holding ``nA0`` mol of A.

States ``x = (V, n_A, n_B, n_C)`` in L and mol; inputs ``u = (F_B, F_A)`` in L/min;
disturbances ``d = (d_c, d_k)`` in percent (B-feed concentration and catalyst activity);
time in minutes.

Path constraints ``h(x)``: the heat release (as the nominal rate of reaction 1, mol/min,
bounded by the cooling capacity), the B concentration (selectivity / safety) and the
volume. Tracked: ``n_B`` (the B hold-up); product: ``n_C``.
"""

from __future__ import annotations

from typing import Literal

import casadi as ca
import numpy as np
from pydantic import Field, model_validator

from ilcirl_core.plant import BatchPlant, EconomicObjective, PathConstraints
from ilcirl_core.plant_registry import PlantConfig, register_plant

STATE_NAMES = ("V", "n_A", "n_B", "n_C")
UNITS = {
    "V": "L",
    "n_A": "mol",
    "n_B": "mol",
    "n_C": "mol",
    "F_B": "L/min",
    "F_A": "L/min",
    "d_c": "%",
    "d_k": "%",
    "time": "min",
}
LABELS = {
    "V": "volume V",
    "n_A": "A hold-up n_A",
    "n_B": "B hold-up n_B",
    "n_C": "product n_C",
    "F_B": "B feed F_B",
    "F_A": "A feed F_A",
    "d_c": "B feed concentration deviation d_c",
    "d_k": "catalyst activity deviation d_k",
}


class FedBatchConfig(PlantConfig):
    """The reactor's constants and economics: ``plant:`` with ``kind: fedbatch_reactor``."""

    kind: Literal["fedbatch_reactor"] = "fedbatch_reactor"
    model_revision: int = Field(1, ge=1, description="revision of the equations below")
    k1: float = Field(0.05, gt=0, description="rate constant of A + B -> C, L/(mol min)")
    k2: float = Field(0.02, ge=0, description="rate constant of 2B -> D, L/(mol min)")
    cA_in: float = Field(3.0, gt=0, description="A concentration of the A feed, mol/L")
    cB_in: float = Field(3.0, gt=0, description="B concentration of the B feed, mol/L")
    x0: tuple[float, float, float, float] = Field(
        (40.0, 30.0, 0.0, 0.0), description="initial (V L, n_A mol, n_B mol, n_C mol)"
    )
    F_max: float = Field(0.5, gt=0, description="limit of each feed, L/min (F >= 0)")
    V_max: float = Field(100.0, gt=0, description="reactor volume limit, L")
    r_max: float = Field(0.8, gt=0, description="cooling capacity as rate of A + B -> C, mol/min")
    cB_max: float = Field(0.6, gt=0, description="B concentration limit, mol/L")
    r_backoff: float = Field(0.02, ge=0, description="informer's margin from r_max, mol/min")
    nB_final_weight: float = Field(0.05, ge=0, description="cost per mol² of B left at T_f")
    product_price: float = Field(1.0, gt=0, description="value per mol of C at T_f")
    feed_cost: float = Field(0.05, ge=0, description="cost per (L/min)² and step, each feed")
    initial_feed: float = Field(0.2, ge=0, description="RTO initial guess of each feed, L/min")

    @model_validator(mode="after")
    def _volume_room(self) -> FedBatchConfig:
        if not self.x0[0] < self.V_max:
            raise ValueError(f"need x0[0] < V_max, got {self.x0[0]}, {self.V_max}")
        return self


def reactor_rhs(p: FedBatchConfig) -> ca.Function:
    """``(x, u, d) -> xdot`` per minute."""
    x, u, d = ca.SX.sym("x", 4), ca.SX.sym("u", 2), ca.SX.sym("d", 2)
    V, nA, nB = x[0], x[1], x[2]
    F_B, F_A = u[0], u[1]
    r1 = p.k1 * (1 + d[1] / 100) * nA * nB / V
    r2 = p.k2 * nB**2 / V
    xdot = ca.vertcat(
        F_B + F_A,
        p.cA_in * F_A - r1,
        p.cB_in * (1 + d[0] / 100) * F_B - r1 - 2 * r2,
        r1,
    )
    return ca.Function("fedbatch_rhs", [x, u, d], [xdot], ["x", "u", "d"], ["xdot"])


def path_constraints(p: FedBatchConfig) -> PathConstraints:
    """nominal heat-release rate ≤ r_max, c_B ≤ cB_max, V ≤ V_max."""
    x = ca.SX.sym("x", 4)
    V, nA, nB = x[0], x[1], x[2]
    h = ca.vertcat(p.k1 * nA * nB / V, nB / V, V)
    return PathConstraints(
        h=ca.Function("fedbatch_path", [x], [h], ["x"], ["h"]),
        lb=np.array([-np.inf, -np.inf, -np.inf]),
        ub=np.array([p.r_max, p.cB_max, p.V_max]),
        names=("r1", "c_B", "V"),
        scale=np.array([p.r_max, p.cB_max, p.V_max]),
        backoff=np.array([p.r_backoff, 0.0, 0.0]),
    )


def make_fedbatch(p: FedBatchConfig) -> BatchPlant:
    """The reactor as a :class:`BatchPlant`."""
    nA_scale = p.x0[1] + p.cA_in * p.F_max * 60
    return BatchPlant(
        name="fedbatch_reactor",
        state_names=STATE_NAMES,
        input_names=("F_B", "F_A"),
        disturbance_names=("d_c", "d_k"),
        rhs=reactor_rhs(p),
        x0=np.asarray(p.x0, float),
        u_lb=np.zeros(2),
        u_ub=np.array([p.F_max, p.F_max]),
        x_lb=np.full(4, -np.inf),
        x_ub=np.full(4, np.inf),
        path=path_constraints(p),
        online_outputs=(0, 1, 2),
        quality_outputs=(3,),
        objective=EconomicObjective(
            terminal_states=(2, 3),
            setpoints=(0.0, 0.0),
            terminal_weights=(p.nB_final_weight, 0.0),
            input_cost=(p.feed_cost, p.feed_cost),
            terminal_linear=(0.0, -p.product_price),
        ),
        tracked_state="n_B",
        product_state="n_C",
        obs_center=np.array([0.5 * (p.x0[0] + p.V_max), 0.5 * nA_scale, 10.0, 30.0]),
        obs_half_range=np.array([0.5 * (p.V_max - p.x0[0]), 0.5 * nA_scale, 10.0, 30.0]),
        u_guess=np.array([p.initial_feed, p.initial_feed]),
        input_scale=np.array([0.1 * p.F_max, 0.1 * p.F_max]),
        track_unit=0.5,
        product_unit=1.0,
        units=dict(UNITS),
        labels=dict(LABELS),
    )


SCENARIOS: dict[str, tuple[str, ...]] = {
    "default": (),
    "slow_catalyst": ("disturbance.plant_overrides.k1=0.04",),
    "stationary": ("disturbance.random_walk=false",),
}

register_plant("fedbatch_reactor", FedBatchConfig, make_fedbatch, SCENARIOS)
