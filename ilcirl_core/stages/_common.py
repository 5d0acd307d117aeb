"""What every stage function shares: its output type and the plants of a config."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import pandas as pd

from ilcirl_core.config import ExperimentConfig

if TYPE_CHECKING:  # the plants import CasADi: only when a stage builds one
    from ilcirl_core.plant import BatchPlant
    from ilcirl_core.simulate import Simulator

#: a stage's named tables
Tables = dict[str, pd.DataFrame]
#: progress callback: (done, total)
Progress = Callable[[int, int], None]


def empty_series() -> pd.DataFrame:
    """An empty long ``(step, metric, value)`` series table."""
    return pd.DataFrame(
        {
            "step": pd.Series([], dtype="int64"),
            "metric": pd.Series([], dtype="str"),
            "value": pd.Series([], dtype="float64"),
        }
    )


@dataclass
class StageOutput:
    """What a stage produces.

    Attributes
    ----------
    tables
        Named tables, each stored as ``<name>.parquet``.
    metrics
        Scalar summary metrics.
    series
        Long table ``(step, metric, value)`` of per-batch / per-episode metrics.
    blobs
        Named binary files (e.g. an SB3 agent zip).
    summary
        Small JSON-ready facts for the manifest (solver status, timings, ...).
    """

    tables: Tables
    metrics: dict[str, float] = field(default_factory=dict)
    series: pd.DataFrame = field(default_factory=empty_series)
    blobs: dict[str, bytes] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)


def model_plant(cfg: ExperimentConfig) -> BatchPlant:
    """The controller's model of the plant: the ``plant`` section as it is."""
    from ilcirl_core.plant_registry import build_plant

    return build_plant(cfg.plant)


def true_plant(cfg: ExperimentConfig) -> BatchPlant:
    """The plant the informer and agents act on (``disturbance.plant_overrides`` mismatch)."""
    from ilcirl_core.plant_registry import build_plant

    return build_plant(cfg.plant, cfg.disturbance.plant_overrides)


def make_simulator(cfg: ExperimentConfig, plant: BatchPlant) -> Simulator:
    """The batch-grid simulator of ``plant`` under ``cfg.time``."""
    from ilcirl_core.simulate import Simulator

    return Simulator(plant, cfg.dt, cfg.time.steps, cfg.time.rk4_substeps)


def check_plant(cfg: ExperimentConfig) -> None:
    """Build the config's plants (the model and the true plant) and check the fields sized
    by them, before anything computes.

    The plant section itself is validated when the config is loaded; what only the built
    plant knows (the sizes its builder gives, a builder that fails) is checked here: a
    value per disturbance input in ``disturbance.offset``, ``v``, ``w``, ``ltv.sigma_d``,
    ``ilc.P0_scale`` and ``ilc.P0_offset_scale`` (or one for all), per input in
    ``ltv.sigma_u``, per online output in ``disturbance.m`` and per lab output in
    ``disturbance.n``.

    Raises
    ------
    ConfigError
        Naming the plant kind or the field, the value and what is allowed.
    """
    from ilcirl_core.config import ConfigError

    kind = cfg.plant.kind

    def built(what: str, build: Callable[[ExperimentConfig], BatchPlant]) -> BatchPlant:
        try:
            return build(cfg)
        except Exception as err:  # a user's builder: whatever it raises, say where
            raise ConfigError(
                f"plant kind {kind!r}: building {what} from the config failed: "
                f"{type(err).__name__}: {err}"
            ) from err

    plant = built("the model", model_plant)
    built("the true plant", true_plant)
    inputs = ("disturbance input", tuple(plant.disturbance_names))
    sizes = {
        "ltv.sigma_u": ("input", tuple(plant.input_names)),
        "disturbance.offset": inputs,
        "disturbance.v": inputs,
        "disturbance.w": inputs,
        "disturbance.m": ("online output", _names(plant, plant.online_outputs)),
        "disturbance.n": ("lab output", _names(plant, plant.quality_outputs)),
        "ltv.sigma_d": inputs,
        "ilc.P0_scale": inputs,
        "ilc.P0_offset_scale": inputs,
    }
    for key, (noun, names) in sizes.items():
        section, name = _field(cfg, key)
        value = getattr(section, name)
        n = len(names)
        if isinstance(value, tuple) and len(value) != n:
            raise ConfigError(
                f"config field '{key}' = {list(value)}: {len(value)} "
                f"value{'' if len(value) == 1 else 's'}, but "
                f"plant kind {kind!r} has {n} {noun}{'' if n == 1 else 's'} {names}; "
                f"give one value for all or {n}"
            )


#: fields in a plant's units whose defaults are the batch reactor's (K, L/s, K², (mol/L)²)
UNIT_FIELDS = (
    "disturbance.offset",
    "disturbance.v",
    "disturbance.w",
    "disturbance.m",
    "disturbance.n",
    "ltv.sigma_u",
    "ltv.sigma_d",
    "ilc.P0_scale",
)


def reactor_unit_defaults(cfg: ExperimentConfig) -> list[str]:
    """The fields of :data:`UNIT_FIELDS` that the config of a plant of the user's own
    leaves at their defaults (the batch reactor's values, in its units); empty for the
    package's plants."""
    from ilcirl_core.plant_registry import is_plugin_kind

    if not is_plugin_kind(cfg.plant.kind):
        return []
    unset = []
    for key in UNIT_FIELDS:
        section, name = _field(cfg, key)
        if name not in section.model_fields_set:
            unset.append(key)
    return unset


def _field(cfg: ExperimentConfig, key: str) -> tuple[Any, str]:
    """The section of ``cfg`` that holds the dotted field ``key``, and the field's name."""
    section, name = key.split(".")
    return getattr(cfg, section), name


def _names(plant: BatchPlant, idx: tuple[int, ...]) -> tuple[str, ...]:
    return tuple(plant.state_names[i] for i in idx)
