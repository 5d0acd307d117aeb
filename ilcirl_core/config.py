"""Typed experiment configuration: one frozen object for the whole study.

Loaded from YAML (``configs/paper.yaml``, ``configs/quick.yaml``) with optional dotted
overrides (``ilc.batches=20``). Every bad value fails at load time with a
:class:`ConfigError` naming the field, the value and what is allowed, before any compute.

Unit conventions (decided once, here and in ``plants/batch_reactor.py``): time in hours,
flow ``F_ow`` in L/s at every interface (converted to L/h inside the model only),
temperatures in K, concentrations in mol/L.
"""

from __future__ import annotations

import copy
import hashlib
import json
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator


class ConfigError(ValueError):
    """A configuration value is invalid; the message names field, value and allowed range."""


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class ReactorConfig(_Frozen):
    """Table 1, Eqs. 46-55: the exothermic A -> B -> C batch reactor.

    Units are as printed in Table 1; ``plants.batch_reactor`` converts them once.
    """

    alpha1: float = Field(4000.0, gt=0, description="pre-exponential k1, L/(mol h)")
    alpha2: float = Field(6.2e5, gt=0, description="pre-exponential k2, 1/h")
    E1: float = Field(5000.0, gt=0, description="activation energy 1, cal/mol")
    E2: float = Field(10000.0, gt=0, description="activation energy 2, cal/mol")
    R: float = Field(2.0, gt=0, description="gas constant, cal/(mol K)")
    lambda1: float = Field(-1.8e5, description="reaction enthalpy 1, cal/mol")
    lambda2: float = Field(-2.25e5, description="reaction enthalpy 2, cal/mol")
    Cp: float = Field(1000.0, gt=0, description="reactor heat capacity, cal/(kg K)")
    CJ: float = Field(1000.0, gt=0, description="jacket heat capacity, cal/(kg K)")
    rho: float = Field(0.8, gt=0, description="reactor density, kg/L")
    rhoJ: float = Field(0.8, gt=0, description="jacket density, kg/L")
    V: float = Field(1200.0, gt=0, description="reactor volume, L")
    VJ: float = Field(1200.0, gt=0, description="jacket volume, L")
    Ao: float = Field(525.0, gt=0, description="heat-transfer area, dm^2")
    how: float = Field(10850.0, gt=0, description="heat-transfer coefficient, cal/(min K dm^2)")
    TJ0_nominal: float = Field(323.0, gt=0, description="nominal cooling-water inlet, K")
    x0: tuple[float, float, float, float] = Field(
        (1.0, 0.0, 323.0, 323.0), description="initial (C_A, C_B, T, T_J), Eq. 53"
    )
    F_min: float = Field(0.0, ge=0, description="flow lower bound, L/s, Eq. 54")
    F_max: float = Field(10.0, gt=0, description="flow upper bound, L/s, Eq. 54")
    T_min: float = Field(298.0, gt=0, description="reactor temperature lower bound, K, Eq. 55")
    T_max: float = Field(378.0, gt=0, description="reactor temperature upper bound, K, Eq. 55")
    second_reaction_heat: Literal["as_printed", "release"] = Field(
        "as_printed",
        description=(
            "sign of the B->C heat term in Eq. 50: 'as_printed' (the minus sign of Eq. 50, "
            "the default) or 'release' (both reactions exothermic, as Table 1's negative "
            "enthalpies suggest); see docs/decisions.md"
        ),
    )

    @model_validator(mode="after")
    def _bounds_ordered(self) -> ReactorConfig:
        if self.F_min >= self.F_max:
            raise ValueError(f"F_min={self.F_min} must be below F_max={self.F_max}")
        if self.T_min >= self.T_max:
            raise ValueError(f"T_min={self.T_min} must be below T_max={self.T_max}")
        return self


class TimeConfig(_Frozen):
    """Batch time grid: T_f = 1 h in 40 steps of 1.5 min."""

    horizon_h: float = Field(1.0, gt=0, description="batch length T_f, h")
    steps: int = Field(40, ge=2, le=1000, description="control steps per batch N")
    rk4_substeps: int = Field(
        20, ge=1, le=2000, description="RK4 sub-steps per control step (stiff jacket coupling)"
    )


class RTOConfig(_Frozen):
    """Eq. 56: the economic optimal-control problem of the RTO layer."""

    CB_sp: float = Field(0.58, gt=0, lt=1, description="product target C_B,sp, mol/L")
    terminal_weight: float = Field(1200.0, gt=0, description="weight V on (C_B(T_f)-C_B,sp)^2")
    flow_cost: float = Field(0.05, ge=0, description="unit cost k of cooling water")
    initial_flow: float = Field(1.0, ge=0, description="initial guess of the flow, L/s")
    tol: float = Field(1e-8, gt=0, lt=1e-2, description="IPOPT tolerance")
    max_iter: int = Field(500, ge=10, le=10000, description="IPOPT iteration limit")


class LTVConfig(_Frozen):
    """Eqs. 1-6: linearization along the nominal trajectory and its validation."""

    validation_batches: int = Field(20, ge=1, le=10000, description="perturbed batches")
    sigma_u: float = Field(0.1, ge=0, description="validation input perturbation, L/s")
    sigma_d: float = Field(1.0, ge=0, description="validation disturbance perturbation, K")
    validation_seed: int = Field(
        0, ge=0, lt=2**31, description="seed of the validation draws (not the study seed)"
    )


class DisturbanceConfig(_Frozen):
    """Eqs. 8-9 and Section 4.2: disturbances and measurement noise of the plant."""

    TJ0_actual: float = Field(318.0, gt=0, description="plant cooling-water inlet, K")
    v: float = Field(0.3, ge=0, description="within-batch random disturbance v, K (see spec)")
    w: float = Field(0.4, ge=0, description="batch-to-batch random walk w, K (see spec)")
    m: float = Field(0.06, ge=0, description="online measurement noise m on (T, T_J), K")
    n: float = Field(0.005, ge=0, description="lab noise n on (C_A, C_B), mol/L")
    spec: Literal["variance", "std"] = Field(
        "variance", description="whether v, w, m, n are variances (paper's N(0, s^2)) or stds"
    )
    random_walk: bool = Field(True, description="apply the batch-to-batch walk w (Eq. 9)")
    random_walk_bound: float | None = Field(
        None, gt=0, description="clip |d_bar - d_bar_0| at this bound, K (None: unbounded)"
    )
    random_walk_shape: Literal["per_step", "per_batch"] = Field(
        "per_step", description="w white over t (paper) or one value per batch"
    )
    kinetics_scale: float = Field(
        1.0,
        gt=0.5,
        lt=1.5,
        description=(
            "multiplier on the true plant's k1, k2 (model mismatch: the RTO and LTV model "
            "keep the nominal kinetics)"
        ),
    )

    def variance(self, name: Literal["v", "w", "m", "n"]) -> float:
        """The variance of noise ``name`` under the configured ``spec``."""
        value = float(getattr(self, name))
        return value if self.spec == "variance" else value**2


class ILCConfig(_Frozen):
    """Sections 2.2-2.4 and 3.2.3: the hierarchical Kalman-filter ILC informer."""

    batches: int = Field(60, ge=1, le=100000, description="batches of the ILC study")
    mode: Literal["both", "b2b", "within"] = Field("both", description="informer layers used")
    compare_modes: bool = Field(True, description="also run each layer alone and open loop")
    P0_scale: float = Field(
        25.0, gt=0, description="prior P_0: white disturbance of this variance (K^2) per step"
    )
    qp_solver: Literal["qpoases", "osqp"] = Field(
        "qpoases", description="CasADi conic plugin for the ILC QP (qpoases: exact active set)"
    )
    soft_state_penalty: float = Field(
        1e6, gt=0, description="penalty on temperature-bound slack (soft constraints)"
    )
    input_move_weight: float = Field(
        0.0, ge=0, description="extra weight on (u - u_prev)^2 (0: pure Eq. 57)"
    )


class PPOConfig(_Frozen):
    """Table 2: PPO hyperparameters shared by IL-CIRL and the baseline."""

    critic_lr: float = Field(1e-4, gt=0, lt=1)
    actor_lr: float = Field(5e-5, gt=0, lt=1)
    n_epochs: int = Field(10, ge=1, le=1000)
    gamma: float = Field(0.99, gt=0, le=1)
    ent_coef: float = Field(0.02, ge=0)
    batch_size: int = Field(64, ge=2)
    n_steps: int = Field(2048, ge=8, description="experience horizon")
    clip_range: float = Field(0.2, gt=0, lt=1)
    hidden: int = Field(100, ge=1, le=4096, description="units per hidden layer (2 layers)")
    observe_time: bool = Field(False, description="append normalized time to observations")
    max_grad_norm: float = Field(
        0.5, gt=0, description="gradient-norm limit, applied to actor and critic groups separately"
    )


class PretrainConfig(_Frozen):
    """Stage 4 (Algorithm 1) and behaviour cloning."""

    method: Literal["bc", "ppo"] = Field("bc", description="which pretraining feeds stage 5")
    episodes: int = Field(200, ge=1, description="Algorithm-1 episodes")
    reward: Literal["abs", "squared"] = Field("abs", description="Eq. 58 or Algorithm 1 line 10")
    bc_batches: int = Field(50, ge=1, description="informer batches collected for BC")
    bc_epochs: int = Field(300, ge=1)
    bc_lr: float = Field(1e-3, gt=0, lt=1)
    eval_episodes: int = Field(
        3, ge=1, description="held-out informer batches for the imitation error of each agent"
    )


class OnlineConfig(_Frozen):
    """Stage 5 (Algorithm 2) and stage 6: online training, same K for the baseline.

    ``log_std_init`` (default −3, raw action units: a flow std of ``5·e^−3 ≈ 0.25`` L/s)
    is the Gaussian policy's log-std when online training starts; behaviour cloning fits
    the mean only, so this is a free choice. The exploration study of issue 7.2
    (``docs/handover.md``, paper config, K = 1000, BC pretraining, seeds 0 and 1, nominal
    plant and ``kinetics_scale`` 1.05 and 0.95) supports the smallest value tested: the
    training-time MSE of T over the last 100 episodes grows with the spread in every
    scenario (nominal: 2.4, 4.2, 14.3, 92 K² for −3, −2, −1, 0), because as θ of Eq. 44
    goes to 0 the noisy agent drives the plant. The deterministic agent-alone error after
    K episodes is not consistently ordered between −3, −2 and −1 (2.9-7.1 K²; −1 lowest
    nominal and at 0.95, highest at 1.05) and is two orders of magnitude worse at 0
    (≈ 190 K²). Values below −3 were not tested.
    """

    episodes: int = Field(1000, ge=1, description="K, total online episodes")
    alpha: float = Field(10.0, ge=0, description="weight of the imitation penalty")
    beta: float = Field(0.1, ge=0, description="weight of the discrete reward r_d")
    theta_gain: float = Field(1.1, gt=0, description="1.1 in Eq. 44")
    log_std_init: float = Field(
        -3.0,
        le=2,
        description="policy log-std at online start (raw units; see the class docstring)",
    )
    baseline_tracking_weight: float = Field(
        1.0, ge=0, description="weight of -(T - T_ref)^2 in the PPO baseline reward"
    )
    seeds: tuple[int, ...] = Field((0,), min_length=1, description="seeds of stages 5-6")
    reward_signal: Literal["estimate", "measured", "true"] = Field(
        "estimate",
        description="T in Table 3: Kalman estimate (Eq. 45's x_hat), noisy measurement or true",
    )
    eval_every: int = Field(
        100,
        ge=1,
        description=(
            "deterministic evaluation every this many training episodes (also before the "
            "first and after the last); issue 7.1"
        ),
    )
    eval_episodes: int = Field(
        5, ge=1, le=1000, description="held-out batches per evaluation and mode"
    )


class ExplorationConfig(_Frozen):
    """Issue 7.2: the exploration study over the post-pretraining policy log-std."""

    log_stds: tuple[float, ...] = Field(
        (-3.0, -2.0, -1.0, 0.0),
        min_length=1,
        description="values of online.log_std_init to compare (flows/exploration.py)",
    )


class ExperimentConfig(_Frozen):
    """The whole study. Field groups map to the stages that read them."""

    name: str = Field("paper", min_length=1)
    seed: int = Field(0, ge=0, lt=2**31)
    reactor: ReactorConfig = ReactorConfig()
    time: TimeConfig = TimeConfig()
    rto: RTOConfig = RTOConfig()
    ltv: LTVConfig = LTVConfig()
    disturbance: DisturbanceConfig = DisturbanceConfig()
    ilc: ILCConfig = ILCConfig()
    ppo: PPOConfig = PPOConfig()
    pretrain: PretrainConfig = PretrainConfig()
    online: OnlineConfig = OnlineConfig()
    exploration: ExplorationConfig = ExplorationConfig()

    @property
    def dt_h(self) -> float:
        """Control interval, h (1.5 min for the paper)."""
        return self.time.horizon_h / self.time.steps

    def section(self, *names: str) -> dict[str, Any]:
        """JSON-ready dict of the named top-level fields (what a stage reads)."""
        dumped = self.model_dump(mode="json")
        return {name: dumped[name] for name in names}

    def config_hash(self) -> str:
        """Short SHA-256 of the canonical JSON of the whole config."""
        return hashlib.sha256(canonical_json(self.model_dump(mode="json")).encode()).hexdigest()[
            :16
        ]


def canonical_json(obj: Any) -> str:
    """Canonical JSON (sorted keys, no whitespace) used for hashing."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def _format_errors(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "<root>"
        value = e.get("input")
        lines.append(f"config field '{loc}' = {value!r}: {e['msg']}")
    return "invalid configuration:\n  " + "\n  ".join(lines)


def _parse_scalar(text: str) -> Any:
    return yaml.safe_load(text) if text.strip() else ""


def apply_overrides(data: dict[str, Any], overrides: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """Apply dotted ``key.sub=value`` overrides (values parsed as YAML) to a raw dict."""
    out = copy.deepcopy(data)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form section.field=value")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r}: '{part}' is not a section")
        node[parts[-1]] = _parse_scalar(raw)
    return out


def config_from_dict(data: dict[str, Any]) -> ExperimentConfig:
    """Validate a raw dict into an :class:`ExperimentConfig` or raise :class:`ConfigError`."""
    try:
        return ExperimentConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_errors(err)) from None


def load_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> ExperimentConfig:
    """Load a YAML config file and apply dotted overrides.

    Parameters
    ----------
    path
        YAML file, e.g. ``configs/quick.yaml``.
    overrides
        ``section.field=value`` strings, values parsed as YAML.

    Returns
    -------
    ExperimentConfig
        The validated, frozen configuration.

    Raises
    ------
    ConfigError
        If the file is missing or malformed or any value is out of range.
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {str(p)!r} does not exist")
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as err:
        raise ConfigError(f"config file {str(p)!r} is not valid YAML: {err}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {str(p)!r} must hold a mapping at top level")
    return config_from_dict(apply_overrides(data, overrides))
