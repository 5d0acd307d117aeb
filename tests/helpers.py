"""Shared, cached computations for the core tests (RTO + LTV of a config)."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from ilcirl_core import stages
from ilcirl_core.config import ExperimentConfig, load_config

ROOT = Path(__file__).resolve().parents[1]


@lru_cache(maxsize=4)
def config(name: str = "paper", overrides: tuple[str, ...] = ()) -> ExperimentConfig:
    """A config from ``configs/<name>.yaml`` with overrides."""
    return load_config(ROOT / "configs" / f"{name}.yaml", overrides)


@lru_cache(maxsize=4)
def rto_ltv(name: str = "paper", overrides: tuple[str, ...] = ()):
    """``(cfg, rto StageOutput, ltv StageOutput, plant, model)`` for a config."""
    cfg = config(name, overrides)
    rto = stages.run_rto(cfg)
    ltv = stages.run_ltv(cfg, rto.tables)
    plant = stages.model_plant(cfg)
    model = stages.ltv_from_tables(plant, rto.tables, ltv.tables)
    return cfg, rto, ltv, plant, model
