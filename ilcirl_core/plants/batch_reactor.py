"""The exothermic A -> B -> C batch reactor of the paper (Table 1, Eqs. 46-55).

Unit conventions, decided once here (see ``docs/units.md``):

* time in hours; the batch lasts ``T_f = 1 h`` in 40 steps of ``Δt = 1.5 min``;
* ``k1 = α1 exp(-E1/(R T))`` in L/(mol h) and ``k2 = α2 exp(-E2/(R T))`` in 1/h: Table 1's
  "per second" labels are read as per hour, as in the classic Ray reactor it comes from
  (per second, C_A would be consumed within seconds);
* the input ``F_ow`` is in L/s at every interface (bounds 0-10 L/s, Eq. 54) and converted
  here, ``× 3600``, to L/h;
* ``h_ow`` is in cal/(min K dm²) in Table 1 and converted here, ``× 60``, to cal/(h K dm²);
* the disturbance ``d`` is the deviation of the cooling-water inlet ``T_J0`` from 323 K.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ilcirl_core.config import ExperimentConfig, ReactorConfig, RTOConfig
from ilcirl_core.plant import BatchPlant, EconomicObjective

#: L/s -> L/h
FLOW_TO_PER_HOUR = 3600.0
#: cal/(min K dm^2) -> cal/(h K dm^2)
HOW_TO_PER_HOUR = 60.0

STATE_NAMES = ("C_A", "C_B", "T", "T_J")
UNITS = {"C_A": "mol/L", "C_B": "mol/L", "T": "K", "T_J": "K", "F": "L/s", "d": "K"}


def reactor_rhs(p: ReactorConfig, *, kinetics_scale: float | None = None) -> ca.Function:
    """Continuous-time right-hand side ``(x, u, d) -> xdot`` of Eqs. 46-52, per hour.

    Parameters
    ----------
    p
        Reactor constants (Table 1).
    kinetics_scale
        Multiplier on ``k1`` and ``k2`` (default 1). The controller's
        model always uses 1; a plant with another value has a kinetic model mismatch.

    Returns
    -------
    casadi.Function
        ``f(x[4], u[1], d[1]) -> xdot[4]``.
    """
    scale = 1.0 if kinetics_scale is None else kinetics_scale
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 1)
    d = ca.SX.sym("d", 1)
    C_A, C_B, T, T_J = x[0], x[1], x[2], x[3]
    F = u[0] * FLOW_TO_PER_HOUR  # L/h
    T_J0 = p.TJ0_nominal + d[0]
    k1 = scale * p.alpha1 * ca.exp(-p.E1 / (p.R * T))  # Eq. 48
    k2 = scale * p.alpha2 * ca.exp(-p.E2 / (p.R * T))  # Eq. 49
    Q_J = p.how * HOW_TO_PER_HOUR * p.Ao * (T - T_J)  # Eq. 52, cal/h
    r1 = k1 * C_A**2
    r2 = k2 * C_B
    sign2 = 1.0 if p.second_reaction_heat == "release" else -1.0
    dC_A = -r1  # Eq. 46
    dC_B = r1 - r2  # Eq. 47
    dT = (
        (-p.lambda1) / (p.rho * p.Cp) * r1
        + sign2 * (-p.lambda2) / (p.rho * p.Cp) * r2
        - Q_J / (p.V * p.rho * p.Cp)
    )  # Eq. 50
    dT_J = F / p.VJ * (T_J0 - T_J) + Q_J / (p.CJ * p.VJ * p.rhoJ)  # Eq. 51
    return ca.Function(
        "batch_reactor_rhs",
        [x, u, d],
        [ca.vertcat(dC_A, dC_B, dT, dT_J)],
        ["x", "u", "d"],
        ["xdot"],
    )


def economic_objective(rto: RTOConfig) -> EconomicObjective:
    """Eq. 56: ``V (C_B(T_f) - C_B,sp)^2 + k Σ F_ow(t)^2`` with ``F_ow`` in L/s."""
    return EconomicObjective(
        terminal_states=(STATE_NAMES.index("C_B"),),
        setpoints=(rto.CB_sp,),
        terminal_weights=(rto.terminal_weight,),
        input_cost=rto.flow_cost,
    )


def make_batch_reactor(cfg: ExperimentConfig, *, kinetics_scale: float | None = None) -> BatchPlant:
    """Build the paper's reactor as a :class:`BatchPlant`.

    Parameters
    ----------
    cfg
        Experiment config (reads ``reactor`` and ``rto``).
    kinetics_scale
        Override of the kinetic multiplier; ``1.0`` gives the controller's nominal model.
    """
    p = cfg.reactor
    return BatchPlant(
        name="batch_reactor",
        state_names=STATE_NAMES,
        input_names=("F",),
        disturbance_names=("d",),
        rhs=reactor_rhs(p, kinetics_scale=kinetics_scale),
        x0=np.asarray(p.x0, dtype=float),
        u_lb=np.array([p.F_min]),
        u_ub=np.array([p.F_max]),
        x_lb=np.array([-np.inf, -np.inf, p.T_min, -np.inf]),
        x_ub=np.array([np.inf, np.inf, p.T_max, np.inf]),
        online_outputs=(2, 3),
        quality_outputs=(0, 1),
        objective=economic_objective(cfg.rto),
        units=dict(UNITS),
    )
