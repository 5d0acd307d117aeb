"""The batch-process interface every stage works against.

A plant is a continuous-time right-hand side written once as a CasADi expression,
``xdot = f(x, u, d)``, plus its bounds, initial state, which states are measured online
every step, which are lab-measured at batch end, its path constraints ``lb ≤ h(x) ≤ ub``,
and an economic objective of the form of Eqs. 56-57:

.. math::

    J = \\sum_j W_j (x_j(T_f) - x_{j,sp})^2 + \\sum_j c_j x_j(T_f) + \\sum_i k_i \\sum_t u_i(t)^2

The RTO, the linearization, the simulator, the informer, the environments, the metrics and
the figures all use this one object; nothing else knows a plant's states, units or numbers.
A user's own batch process plugs in as a module of its own with a config model and a
builder, registered in :mod:`ilcirl_core.plant_registry` (``docs/own_plant.md``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from functools import cached_property
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
#: positions into an array (the entries a measurement selects, say)
IndexArray = NDArray[np.intp]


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
        Weights ``W_j`` (``V`` in Eq. 56).
    input_cost
        ``k_i``, the cost per squared input unit and step: one number for every input, or
        one per input.
    terminal_linear
        Linear terminal costs ``c_j`` of the same states (a negative ``c_j`` rewards a large
        final value: "maximize the product"); zeros if empty.
    """

    terminal_states: tuple[int, ...]
    setpoints: tuple[float, ...]
    terminal_weights: tuple[float, ...]
    input_cost: float | tuple[float, ...]
    terminal_linear: tuple[float, ...] = ()

    def linear_weights(self) -> FloatArray:
        """``c_j`` per terminal state, shape ``(len(terminal_states),)``."""
        if not self.terminal_linear:
            return np.zeros(len(self.terminal_states))
        return np.asarray(self.terminal_linear, float)

    def input_weights(self, nu: int) -> FloatArray:
        """``k_i`` per input, shape ``(n_u,)``."""
        k = np.atleast_1d(np.asarray(self.input_cost, float))
        return np.broadcast_to(k, (nu,)).copy() if k.size == 1 else k

    def value(self, x_final: FloatArray, u: FloatArray) -> float:
        """Evaluate the objective for a terminal state and an ``(N, n_u)`` input trajectory."""
        idx = list(self.terminal_states)
        xf = np.asarray(x_final)[idx]
        err = xf - np.asarray(self.setpoints)
        U = np.atleast_2d(np.asarray(u, float).reshape(len(u), -1))
        k = self.input_weights(U.shape[1])
        quad = np.sum(np.asarray(self.terminal_weights) * err**2)
        return float(quad + np.sum(self.linear_weights() * xf) + np.sum(k * U**2))


@dataclass(frozen=True)
class PathConstraints:
    """Path constraints ``lb ≤ h(x(t)) ≤ ub`` for every step ``t = 1..N`` (Eq. 55).

    Attributes
    ----------
    h
        CasADi ``Function`` ``x -> h`` (``n_h`` values).
    lb, ub
        Bounds, shape ``(n_h,)`` (``±inf`` where one side is free).
    names
        One name per row, for tables and plots.
    scale
        Per row, the unit in which the informer's QP measures a violation (its one slack
        softens every row by the same number of these units); ``None`` means 1 for every
        row. Rows of very different sizes need it.
    backoff
        Per row, a margin (in the row's own units, ``≥ 0``) the informer's QP keeps from
        each finite bound: its rows are ``lb + backoff ≤ h ≤ ub − backoff``, a back-off
        against the error of the linearization. The RTO, the metrics and every violation
        count use ``lb, ub`` themselves. ``None`` means no margin.
    """

    h: ca.Function
    lb: FloatArray
    ub: FloatArray
    names: tuple[str, ...]
    scale: FloatArray | None = None
    backoff: FloatArray | None = None

    def __post_init__(self) -> None:
        if self.h.n_in() != 1 or self.h.n_out() != 1:
            raise ValueError(
                f"path constraints {self.names}: h must map x -> h(x) (one input, one "
                f"output), got {self.h.n_in()} inputs and {self.h.n_out()} outputs"
            )
        n_h = self.h.numel_out(0)
        if len(self.names) != n_h:
            raise ValueError(
                f"path constraints: h has {n_h} rows but {len(self.names)} names {self.names}"
            )
        for fname in ("lb", "ub", "scale", "backoff"):
            value = getattr(self, fname)
            if value is not None and np.shape(value) != (n_h,):
                raise ValueError(
                    f"path constraints {self.names}: {fname} has shape {np.shape(value)}, "
                    f"expected ({n_h},), one value per row of h"
                )
        if np.any(np.asarray(self.lb, float) > np.asarray(self.ub, float)):
            raise ValueError(f"path constraints {self.names}: lb must not exceed ub")
        if self.scale is not None and np.any(np.asarray(self.scale, float) <= 0):
            raise ValueError(f"path constraints {self.names}: scale must be positive")
        if self.backoff is not None and np.any(np.asarray(self.backoff, float) < 0):
            raise ValueError(f"path constraints {self.names}: backoff must be >= 0")

    @property
    def scales(self) -> FloatArray:
        """:attr:`scale`, or ones."""
        return np.ones(self.n) if self.scale is None else np.asarray(self.scale, float)

    @property
    def backoffs(self) -> FloatArray:
        """:attr:`backoff`, or zeros."""
        return np.zeros(self.n) if self.backoff is None else np.asarray(self.backoff, float)

    @property
    def n(self) -> int:
        """Number of constraint rows ``n_h``."""
        return len(self.names)

    def __getstate__(self) -> dict[str, Any]:
        """Pickle the fields alone, not the functions cached from them."""
        return fields_state(self)

    @cached_property
    def _maps(self) -> dict[int, ca.Function]:
        """``h.map(m)`` per number of states ``m``, built on first use."""
        return {}

    def value(self, X: FloatArray) -> FloatArray:
        """``h`` of each state in ``X`` (``(m, n_x)``), shape ``(m, n_h)``."""
        X = np.atleast_2d(np.asarray(X, float))
        m = X.shape[0]
        if m not in self._maps:
            self._maps[m] = self.h.map(m)
        return np.asarray(self._maps[m](X.T)).reshape(self.n, m).T

    def jacobian(self, X: FloatArray) -> FloatArray:
        """``∂h/∂x`` at each state in ``X`` (``(m, n_x)``), shape ``(m, n_h, n_x)``."""
        X = np.atleast_2d(np.asarray(X, float))
        nx = X.shape[1]
        x = ca.SX.sym("x", nx)
        jac = ca.Function("h_jac", [x], [ca.jacobian(self.h(x), x)])
        out = np.asarray(jac.map(X.shape[0])(X.T))  # (n_h, m n_x), horizontally concatenated
        return out.reshape(self.n, X.shape[0], nx).transpose(1, 0, 2)

    def violations(self, X: FloatArray, tol: float = 1e-9) -> int:
        """Number of (step, row) pairs of ``X`` outside ``[lb, ub]`` by more than ``tol``."""
        H = self.value(X)
        return int(np.sum((H < self.lb - tol) | (H > self.ub + tol)))


def fields_state(obj: Any) -> dict[str, Any]:
    """The pickled state of a dataclass: its fields (what ``__dict__`` holds before any
    ``cached_property`` is filled)."""
    return {f.name: getattr(obj, f.name) for f in fields(obj)}


def state_bound_constraints(
    state_names: tuple[str, ...], x_lb: FloatArray, x_ub: FloatArray
) -> PathConstraints:
    """The path constraints of the finite state bounds: ``h(x) = x_j`` for bounded ``j``."""
    rows = [j for j in range(len(state_names)) if np.isfinite(x_lb[j]) or np.isfinite(x_ub[j])]
    x = ca.SX.sym("x", len(state_names))
    h = ca.vertcat(*[x[j] for j in rows]) if rows else ca.SX(0, 1)
    return PathConstraints(
        h=ca.Function("state_bounds", [x], [h], ["x"], ["h"]),
        lb=np.asarray([x_lb[j] for j in rows], float),
        ub=np.asarray([x_ub[j] for j in rows], float),
        names=tuple(state_names[j] for j in rows),
    )


@dataclass(frozen=True)
class BatchPlant:
    """A batch process as the stages see it.

    Attributes
    ----------
    name
        Short identifier (the registry's ``kind``).
    state_names, input_names, disturbance_names
        Names of ``x``, ``u`` and ``d`` (``d`` is a deviation from nominal, 0 = nominal).
    rhs
        CasADi ``Function`` ``(x, u, d) -> xdot``, time in the plant's time unit, inputs in
        user units.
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
    tracked_state
        Name of the state the controllers track against the nominal trajectory: the signal
        of Table 3's discrete reward and of the tracking metrics.
    product_state
        Name of the state whose final value is the batch's product.
    obs_center, obs_half_range
        The agent observes ``(x̂ − center) / half_range`` of the filtered state, so that the
        plant's operating range maps to about ``[-1, 1]``.
    u_guess
        Initial guess of the inputs for the RTO, shape ``(n_u,)``.
    path
        Path constraints; ``None`` means the finite state bounds.
    input_scale
        Per input, the unit in which differences of that input enter the fusion weight
        (Eq. 44) and the imitation reward (Eqs. 58, 60); ``None`` means 1 for every input.
    track_unit
        The tracked state's error is divided by this before Table 3's discrete reward
        (whose thresholds are numbers of this unit); also the unit of the tracked-state
        observation features.
    product_unit
        The unit of the product-state observation feature (a meaningful difference of the
        final product).
    units
        Unit string per state / input / disturbance name and ``"time"``.
    labels
        Long label per state / input name for plots (the name itself if absent).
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
    tracked_state: str
    product_state: str
    obs_center: FloatArray
    obs_half_range: FloatArray
    u_guess: FloatArray
    path: PathConstraints | None = None
    input_scale: FloatArray | None = None
    track_unit: float = 1.0
    product_unit: float = 1.0
    units: dict[str, str] = field(default_factory=dict)
    labels: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        nx = len(self.state_names)
        checks = {
            "x0": (self.x0, nx),
            "x_lb": (self.x_lb, nx),
            "x_ub": (self.x_ub, nx),
            "u_lb": (self.u_lb, self.nu),
            "u_ub": (self.u_ub, self.nu),
            "u_guess": (self.u_guess, self.nu),
            "obs_center": (self.obs_center, nx),
            "obs_half_range": (self.obs_half_range, nx),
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
        for fname, sname in (
            ("tracked_state", self.tracked_state),
            ("product_state", self.product_state),
        ):
            if sname not in self.state_names:
                raise ValueError(
                    f"plant {self.name!r}: {fname}={sname!r} is not one of {self.state_names}"
                )
        if self.input_scale is not None and (
            np.asarray(self.input_scale).shape != (self.nu,) or np.any(self.input_scale <= 0)
        ):
            raise ValueError(f"plant {self.name!r}: input_scale must be {self.nu} positive values")
        if not (self.track_unit > 0 and self.product_unit > 0):
            raise ValueError(f"plant {self.name!r}: track_unit and product_unit must be positive")
        if np.any(np.asarray(self.obs_half_range) <= 0):
            raise ValueError(f"plant {self.name!r}: obs_half_range must be positive")
        if np.any(np.asarray(self.u_lb) >= np.asarray(self.u_ub)):
            raise ValueError(f"plant {self.name!r}: u_lb must be below u_ub")
        sizes = (nx, self.nu, self.nd)
        if (
            self.rhs.n_in() != 3
            or tuple(self.rhs.numel_in(i) for i in range(3)) != sizes
            or self.rhs.numel_out(0) != nx
        ):
            got = tuple(self.rhs.numel_in(i) for i in range(self.rhs.n_in()))
            raise ValueError(
                f"plant {self.name!r}: rhs must map (x, u, d) of sizes {sizes} (the state, "
                f"input and disturbance names) -> xdot of size {nx}; it takes {got} -> "
                f"{self.rhs.numel_out(0)}"
            )
        if self.path is not None and self.path.h.size1_in(0) != nx:
            raise ValueError(f"plant {self.name!r}: path constraints must take x of size {nx}")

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

    def __getstate__(self) -> dict[str, Any]:
        """Pickle the fields alone, not the constraints cached from them."""
        return fields_state(self)

    @property
    def constraints(self) -> PathConstraints:
        """The path constraints: :attr:`path`, or the finite state bounds."""
        if self.path is not None:
            return self.path
        return self._state_bounds

    @cached_property
    def _state_bounds(self) -> PathConstraints:
        """The finite state bounds as path constraints (built on first use)."""
        return state_bound_constraints(self.state_names, self.x_lb, self.x_ub)

    @property
    def input_scales(self) -> FloatArray:
        """:attr:`input_scale`, or ones."""
        return np.ones(self.nu) if self.input_scale is None else np.asarray(self.input_scale)

    @property
    def i_tracked(self) -> int:
        """Index of :attr:`tracked_state`."""
        return self.state_index(self.tracked_state)

    @property
    def i_product(self) -> int:
        """Index of :attr:`product_state`."""
        return self.state_index(self.product_state)

    def state_index(self, name: str) -> int:
        """Index of the state called ``name``."""
        try:
            return self.state_names.index(name)
        except ValueError:
            raise KeyError(f"plant {self.name!r} has no state {name!r}") from None

    def label(self, name: str) -> str:
        """``"<long label> (<unit>)"`` of a state, input or disturbance, for axes."""
        unit = self.units.get(name, "")
        text = self.labels.get(name, name)
        return f"{text} ({unit})" if unit else text

    def product_setpoint(self) -> float | None:
        """The objective's setpoint of the product state, if it has one."""
        obj = self.objective
        if self.i_product in obj.terminal_states:
            return float(obj.setpoints[obj.terminal_states.index(self.i_product)])
        return None
