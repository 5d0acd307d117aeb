"""The plant-independent sections of the process and its control: time grid, RTO, LTV model,
disturbances and the hierarchical ILC (stages 1-3); their shared frozen base model."""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator


class ConfigError(ValueError):
    """A configuration value is invalid; the message names field, value and allowed range."""


def repeated(values: Sequence[Hashable]) -> list[Hashable]:
    """The values given more than once, each once, in the order of their first repeat."""
    return list(dict.fromkeys(v for i, v in enumerate(values) if v in values[:i]))


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


def per_component(value: float | tuple[float, ...]) -> float | np.ndarray:
    """A field's value given once for all components or one per component: a float, or an
    array of one value per component."""
    return np.asarray(value, float) if isinstance(value, tuple) else float(value)


def check_per_input(
    value: float | tuple[float, ...], *, positive: bool
) -> float | tuple[float, ...]:
    """A value for every component (disturbance input, input, output) or one per
    component, each ``> 0`` (``positive``) or ``>= 0``; a ``ValueError`` names the first
    value out of bounds (by its place in the list, counted from 0) and the bound."""
    bound = "> 0" if positive else ">= 0"
    values = np.atleast_1d(np.asarray(value, float))
    bad = np.flatnonzero(values <= 0 if positive else values < 0)
    if bad.size and isinstance(value, tuple):
        i = int(bad[0])
        raise ValueError(f"item {i} is {value[i]}; each value must be {bound}")
    if bad.size:
        raise ValueError(f"must be {bound}")
    return value


class TimeConfig(_Frozen):
    """Batch time grid (the paper: T_f = 1 h in 40 steps of 1.5 min)."""

    horizon: float = Field(1.0, gt=0, description="batch length T_f, in the plant's time unit")
    steps: int = Field(40, ge=2, le=1000, description="control steps per batch N")
    rk4_substeps: int = Field(
        20, ge=1, le=2000, description="RK4 sub-steps per control step (stiff jacket coupling)"
    )


class RTOConfig(_Frozen):
    """Eq. 56: the solver settings of the RTO layer (the objective is the plant's)."""

    tol: float = Field(1e-8, gt=0, lt=1e-2, description="IPOPT tolerance")
    max_iter: int = Field(500, ge=10, le=10000, description="IPOPT iteration limit")


class LTVConfig(_Frozen):
    """Eqs. 1-6: linearization along the nominal trajectory and its validation."""

    validation_batches: int = Field(20, ge=1, le=10000, description="perturbed batches")
    sigma_u: float | tuple[float, ...] = Field(
        0.1, description="validation input perturbation (input units); one value, or one per input"
    )
    sigma_d: float | tuple[float, ...] = Field(
        1.0,
        description=(
            "validation disturbance perturbation (disturbance units); one value, or one per "
            "disturbance input"
        ),
    )
    validation_seed: int = Field(
        0, ge=0, lt=2**31, description="seed of the validation draws (not the study seed)"
    )

    @field_validator("sigma_u", "sigma_d")
    @classmethod
    def _non_negative(cls, v: float | tuple[float, ...]) -> float | tuple[float, ...]:
        return check_per_input(v, positive=False)


class DisturbanceConfig(_Frozen):
    """Eqs. 8-9 and Section 4.2: disturbances, measurement noise and model mismatch."""

    offset: float | tuple[float, ...] = Field(
        -5.0,
        description=(
            "repetitive disturbance d_bar_0 of the plant, in the disturbance's units (the "
            "deviation from what the model assumes); one value, or one per disturbance input"
        ),
    )
    v: float | tuple[float, ...] = Field(
        0.3, description="within-batch random disturbance v (see spec; or one per input)"
    )
    w: float | tuple[float, ...] = Field(
        0.4, description="batch-to-batch random walk w (see spec; or one per input)"
    )
    m: float | tuple[float, ...] = Field(
        0.06, description="online measurement noise m (see spec; or one per online output)"
    )
    n: float | tuple[float, ...] = Field(
        0.005, description="lab measurement noise n (see spec; or one per lab output)"
    )
    spec: Literal["variance", "std"] = Field(
        "variance", description="whether v, w, m, n are variances (paper's N(0, s^2)) or stds"
    )
    random_walk: bool = Field(True, description="apply the batch-to-batch walk w (Eq. 9)")
    random_walk_bound: float | None = Field(
        None, gt=0, description="clip |d_bar - d_bar_0| at this bound (None: unbounded)"
    )
    random_walk_shape: Literal["per_step", "per_batch"] = Field(
        "per_step", description="w white over t (paper) or one value per batch"
    )
    plant_overrides: dict[str, float | int | str] = Field(
        default_factory=dict,
        description=(
            "fields of the plant section replaced in the true plant (model-plant mismatch); "
            "the RTO, the LTV model and the informer keep the plant section as it is"
        ),
    )

    @field_validator("v", "w", "m", "n")
    @classmethod
    def _noise_non_negative(cls, v: float | tuple[float, ...]) -> float | tuple[float, ...]:
        return check_per_input(v, positive=False)

    def variance(self, name: Literal["v", "w", "m", "n"]) -> Any:
        """The variance of noise ``name`` under the configured ``spec``: a float, or an
        array with one value per component when the config gives one per component."""
        var = per_component(getattr(self, name))
        return var if self.spec == "variance" else var**2

    def covariance(self, name: Literal["v", "w", "m", "n"], size: int) -> Any:
        """Diagonal covariance ``(size, size)`` of noise ``name`` (:meth:`variance`)."""
        var = np.broadcast_to(np.asarray(self.variance(name), float), (size,))
        return np.diag(var)


class ILCConfig(_Frozen):
    """Sections 2.2-2.4 and 3.2.3: the hierarchical Kalman-filter ILC informer."""

    batches: int = Field(60, ge=1, le=10_000, description="batches of the ILC study")
    mode: Literal["both", "b2b", "within"] = Field("both", description="informer layers used")
    compare_modes: bool = Field(True, description="also run each layer alone and open loop")
    P0_scale: float | tuple[float, ...] = Field(
        25.0,
        description=(
            "prior P_0: white disturbance of this variance (disturbance units²) per step; "
            "one value, or one per disturbance input"
        ),
    )
    P0_offset_scale: float | tuple[float, ...] = Field(
        0.0,
        description=(
            "prior P_0: variance (disturbance units²) of a disturbance constant over the batch, "
            "added to the white part (0: white only; or one per disturbance input); lets the "
            "first batch's within-batch filter carry what the first steps show to the steps "
            "ahead"
        ),
    )
    qp_solver: Literal["daqp", "qpoases", "osqp"] = Field(
        "daqp",
        description="ILC QP solver: daqp (direct dense active set, warm-started; fastest), "
        "qpoases (CasADi conic, exact active set, the reference) or osqp (CasADi conic, ADMM)",
    )
    soft_state_penalty: float = Field(
        1e6,
        gt=0,
        description="ρ: penalty on the path-constraint slack, per row scale unit (soft rows)",
    )
    teacher_tracking_weight: float = Field(
        0.005,
        ge=0,
        le=1000,
        description=(
            "weight of a tracking term (the tracked state's mean squared deviation from "
            "nominal, in track units) added to the informer's QP when it teaches the agent: "
            "the behaviour-cloning labels, the online training's fusion and imitation labels; "
            "evaluations and comparisons use the informer without it (0: the paper)"
        ),
    )
    input_move_weight: float = Field(
        0.0, ge=0, description="extra weight on (u - u_prev)^2 (0: pure Eq. 57)"
    )
    chance_backoff: float = Field(
        0.0,
        ge=0,
        le=10,
        description=(
            "κ: every QP keeps κ predicted standard deviations of each path-constraint row "
            "(the filter's covariance P plus the process noise of the steps still to come, "
            "through the row's linearization) from its bounds, a Gaussian chance-constraint "
            "back-off that shrinks as the filter learns (0: off)"
        ),
    )
    input_move_reference: Literal["current", "nominal"] = Field(
        "current",
        description=(
            "u_prev of the move weight: the current plan u_cur (a step limit of each re-plan; "
            "the plans may drift from batch to batch) or the nominal u_nom (a trust region "
            "around the linearization point)"
        ),
    )

    @field_validator("P0_scale")
    @classmethod
    def _prior_positive(cls, v: float | tuple[float, ...]) -> float | tuple[float, ...]:
        return check_per_input(v, positive=True)

    @field_validator("P0_offset_scale")
    @classmethod
    def _offset_prior_non_negative(cls, v: float | tuple[float, ...]) -> float | tuple[float, ...]:
        return check_per_input(v, positive=False)
