"""The batch-process interface every stage works against.

A plant is a continuous-time right-hand side written once as a CasADi expression,
``xdot = f(x, u, d)`` (time in hours), plus its bounds, initial state, which states are
measured online every step, which are lab-measured at batch end, and an economic objective
of the form of Eqs. 56-57:

.. math::

    J = \\sum_j W_j (x_j(T_f) - x_{j,sp})^2 + k \\sum_t \\lVert u(t) \\rVert^2

The RTO, the linearization, the simulator and the informer all use this one object, so a
user's own batch process plugs in by building another :class:`BatchPlant`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class EconomicObjective:
    """Quadratic economic objective (Eq. 56 for the RTO, Eq. 57 in deviations for the ILC).

    Attributes
    ----------
    terminal_states
        Indices ``j`` of the states whose terminal values carry a cost.
    setpoints
        Targets ``x_{j,sp}``, one per terminal state.
    terminal_weights
        Weights ``W_j`` (the reactor volume ``V`` in Eq. 56).
    input_cost
        ``k``, the cost per squared input unit and step.
    """

    terminal_states: tuple[int, ...]
    setpoints: tuple[float, ...]
    terminal_weights: tuple[float, ...]
    input_cost: float

    def value(self, x_final: FloatArray, u: FloatArray) -> float:
        """Evaluate the objective for a terminal state and an ``(N, n_u)`` input trajectory."""
        idx = list(self.terminal_states)
        err = np.asarray(x_final)[idx] - np.asarray(self.setpoints)
        return float(
            np.sum(np.asarray(self.terminal_weights) * err**2)
            + self.input_cost * np.sum(np.asarray(u) ** 2)
        )


@dataclass(frozen=True)
class BatchPlant:
    """A batch process as the stages see it.

    Attributes
    ----------
    name
        Short identifier.
    state_names, input_names, disturbance_names
        Names of ``x``, ``u`` and ``d`` (``d`` is a deviation from nominal, 0 = nominal).
    rhs
        CasADi ``Function`` ``(x, u, d) -> xdot``, time in hours, inputs in user units.
    x0
        Initial state of every batch.
    u_lb, u_ub
        Input bounds.
    x_lb, x_ub
        State bounds (``±inf`` where unconstrained).
    online_outputs
        Indices of the states measured every step (``F`` of Eq. 1 selects them).
    quality_outputs
        Indices of the states measured in the lab at batch end (``C`` of Eq. 1).
    objective
        The economic objective.
    units
        Unit string per state / input / disturbance name, for tables and plots.
    """

    name: str
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    disturbance_names: tuple[str, ...]
    rhs: ca.Function
    x0: FloatArray
    u_lb: FloatArray
    u_ub: FloatArray
    x_lb: FloatArray
    x_ub: FloatArray
    online_outputs: tuple[int, ...]
    quality_outputs: tuple[int, ...]
    objective: EconomicObjective
    units: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        nx = len(self.state_names)
        checks = {
            "x0": (self.x0, nx),
            "x_lb": (self.x_lb, nx),
            "x_ub": (self.x_ub, nx),
            "u_lb": (self.u_lb, self.nu),
            "u_ub": (self.u_ub, self.nu),
        }
        for fname, (arr, n) in checks.items():
            if np.asarray(arr).shape != (n,):
                raise ValueError(
                    f"plant {self.name!r}: {fname} has shape {np.asarray(arr).shape}, "
                    f"expected ({n},)"
                )
        for fname, idx in (
            ("online_outputs", self.online_outputs),
            ("quality_outputs", self.quality_outputs),
        ):
            if any(i < 0 or i >= nx for i in idx):
                raise ValueError(f"plant {self.name!r}: {fname}={idx} must index 0..{nx - 1}")
        if self.rhs.n_in() != 3 or self.rhs.size1_out(0) != nx:
            raise ValueError(f"plant {self.name!r}: rhs must map (x, u, d) -> xdot of size {nx}")

    @property
    def nx(self) -> int:
        """Number of states."""
        return len(self.state_names)

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return len(self.input_names)

    @property
    def nd(self) -> int:
        """Number of disturbance inputs."""
        return len(self.disturbance_names)

    @property
    def F_sel(self) -> FloatArray:
        """Online output map ``F`` (Eq. 1): selection of the online-measured states."""
        return np.eye(self.nx)[list(self.online_outputs)]

    @property
    def C_sel(self) -> FloatArray:
        """Quality output map ``C`` (Eq. 1): selection of the lab-measured states."""
        return np.eye(self.nx)[list(self.quality_outputs)]

    def state_index(self, name: str) -> int:
        """Index of the state called ``name``."""
        try:
            return self.state_names.index(name)
        except ValueError:
            raise KeyError(f"plant {self.name!r} has no state {name!r}") from None
