"""A user's own batch process, outside the ilcirl package: a jacketed tank heated to a setpoint.

The walk-through is ``docs/own_plant.md``. Run it with the folder of this file on the import
path and the module named in ``ILCIRL_PLANT_MODULES``::

    PYTHONPATH=docs/examples ILCIRL_PLANT_MODULES=heated_tank \\
        .venv/bin/ilcirl run --config docs/examples/heated_tank.yaml

The process: 100 L of water in a tank, heated through a jacket whose heater power ``Q`` is
the input. Each batch starts cold and must end at the setpoint ``T_sp`` at ``T_f = 60 min``
with as little ``Σ Q²`` as it can; the tank must never overshoot ``T_max``. Heat leaks to
the surroundings, whose temperature deviates by ``d`` from what the model assumes (a colder
hall: a repetitive offset, plus the random part of Eqs. 8-9). The jacket-to-tank heat
transfer coefficient grows with the tank temperature (the water's viscosity falls), which
makes the model nonlinear.

States ``x = (T, T_J)`` in K, input ``u = (Q,)`` in kW, disturbance ``d`` in K, time in
minutes::

    C_T dT/dt   = 60 [UA(T) (T_J − T) − UA_loss (T − T_amb − d)]
    C_J dT_J/dt = 60 [Q − UA(T) (T_J − T)],     UA(T) = UA_ref (1 + γ (T − T_amb))

(``60``: kW = kJ/s and the clock runs in minutes.)
"""

from __future__ import annotations

from typing import Literal

import casadi as ca
import numpy as np
from pydantic import Field, model_validator

from ilcirl_core.plant import BatchPlant, EconomicObjective
from ilcirl_core.plant_registry import PlantConfig, register_plant

STATE_NAMES = ("T", "T_J")
UNITS = {"T": "K", "T_J": "K", "Q": "kW", "d": "K", "time": "min"}
LABELS = {
    "T": "tank temperature T",
    "T_J": "jacket temperature T_J",
    "Q": "heater power Q",
    "d": "hall temperature deviation d",
}
#: kJ/s -> kJ/min
PER_MINUTE = 60.0


class HeatedTankConfig(PlantConfig):
    """The tank's constants and economics: the ``plant:`` section with ``kind: heated_tank``."""

    kind: Literal["heated_tank"] = "heated_tank"
    C_T: float = Field(420.0, gt=0, description="heat capacity of the tank's water, kJ/K")
    C_J: float = Field(40.0, gt=0, description="heat capacity of the jacket, kJ/K")
    UA_ref: float = Field(1.5, gt=0, description="jacket-to-tank UA at T = T_amb, kW/K")
    gamma: float = Field(0.01, ge=0, description="relative growth of UA per K of T, 1/K")
    UA_loss: float = Field(0.15, gt=0, description="tank-to-hall heat loss, kW/K")
    T_amb: float = Field(293.0, gt=0, description="nominal hall temperature, K")
    x0: tuple[float, float] = Field((293.0, 293.0), description="initial (T, T_J), K")
    Q_max: float = Field(20.0, gt=0, description="heater power limit, kW (Q ≥ 0)")
    T_sp: float = Field(333.0, gt=0, description="setpoint of T at the batch end, K")
    T_max: float = Field(335.0, gt=0, description="T never above this, K")
    terminal_weight: float = Field(1.0, gt=0, description="weight on (T(T_f) − T_sp)², 1/K²")
    power_cost: float = Field(1e-4, ge=0, description="cost per kW² and step")
    initial_power: float = Field(8.0, ge=0, description="RTO initial guess of Q, kW")

    @model_validator(mode="after")
    def _setpoint_reachable(self) -> HeatedTankConfig:
        if not self.x0[0] < self.T_sp < self.T_max:
            raise ValueError(
                f"need x0[0] < T_sp < T_max, got {self.x0[0]}, {self.T_sp}, {self.T_max}"
            )
        return self


def tank_rhs(p: HeatedTankConfig) -> ca.Function:
    """``(x, u, d) -> xdot`` of the tank and its jacket, per minute."""
    x, u, d = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("d", 1)
    T, T_J = x[0], x[1]
    UA = p.UA_ref * (1 + p.gamma * (T - p.T_amb))
    q_in = UA * (T_J - T)  # kW from the jacket into the tank
    q_loss = p.UA_loss * (T - p.T_amb - d[0])  # kW from the tank into the hall
    dT = PER_MINUTE * (q_in - q_loss) / p.C_T
    dT_J = PER_MINUTE * (u[0] - q_in) / p.C_J
    return ca.Function(
        "heated_tank_rhs", [x, u, d], [ca.vertcat(dT, dT_J)], ["x", "u", "d"], ["xdot"]
    )


def make_heated_tank(p: HeatedTankConfig) -> BatchPlant:
    """The tank as a :class:`BatchPlant`: both temperatures measured every step, ``T``
    again at the end (the "lab"), ``T`` tracked and the product."""
    return BatchPlant(
        name="heated_tank",
        state_names=STATE_NAMES,
        input_names=("Q",),
        disturbance_names=("d",),
        rhs=tank_rhs(p),
        x0=np.asarray(p.x0, float),
        u_lb=np.array([0.0]),
        u_ub=np.array([p.Q_max]),
        x_lb=np.array([-np.inf, -np.inf]),
        x_ub=np.array([p.T_max, np.inf]),
        online_outputs=(0, 1),
        quality_outputs=(0,),
        objective=EconomicObjective(
            terminal_states=(0,),
            setpoints=(p.T_sp,),
            terminal_weights=(p.terminal_weight,),
            input_cost=p.power_cost,
        ),
        tracked_state="T",
        product_state="T",
        obs_center=np.array([0.5 * (p.x0[0] + p.T_max)] * 2),
        obs_half_range=np.array([0.5 * (p.T_max - p.x0[0])] * 2),
        u_guess=np.array([p.initial_power]),
        input_scale=np.array([0.1 * p.Q_max]),
        units=dict(UNITS),
        labels=dict(LABELS),
    )


#: sweep scenarios (dotted overrides on top of the sweep's config)
SCENARIOS: dict[str, tuple[str, ...]] = {
    "default": (),
    "stationary": ("disturbance.random_walk=false",),
    "fouled_jacket": ("disturbance.plant_overrides.UA_ref=1.35",),
}

register_plant("heated_tank", HeatedTankConfig, make_heated_tank, SCENARIOS)
