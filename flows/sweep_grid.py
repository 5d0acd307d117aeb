"""The sweep's grid: its branches (scenario × seed) and their configs, and the sweep's key.

No Prefect and no Dask here: the grid is built and checked before a sweep starts anything
(and the command line names :class:`SweepError` among the errors it reports in one line).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

from flows.registry import resolve_config_path
from ilcirl_core.config import ExperimentConfig, canonical_json, load_config
from ilcirl_core.config.sections import repeated
from ilcirl_core.plant_registry import plant_entry


class SweepError(ValueError):
    """A sweep argument is invalid (unknown scenario, empty seed list, ...)."""


@dataclass(frozen=True)
class Branch:
    """One (scenario, seed) branch of the sweep and its config."""

    scenario: str
    seed: int
    cfg: ExperimentConfig


def scenarios_of(cfg: ExperimentConfig) -> dict[str, tuple[str, ...]]:
    """The named scenarios of the config's plant (dotted overrides), from the plant registry."""
    return dict(plant_entry(cfg.plant.kind).scenarios)


def branch_configs(
    config_path: str, scenarios: Sequence[str], seeds: Sequence[int], overrides: Sequence[str] = ()
) -> list[Branch]:
    """Build and validate every branch's config before anything runs.

    Raises
    ------
    SweepError
        If a scenario is unknown for the config's plant, no seed or scenario is given, a
        seed is negative, or a seed or scenario is given twice.
    ConfigError
        If an override makes a config invalid.
    """
    if not seeds:
        raise SweepError("give at least one seed")
    if not scenarios:
        raise SweepError("give at least one scenario")
    negative = [int(s) for s in seeds if int(s) < 0]
    if negative:
        raise SweepError(f"seeds {negative}: a seed is an integer >= 0")
    for name, given in (("seed", [int(s) for s in seeds]), ("scenario", list(scenarios))):
        twice = repeated(given)
        if twice:  # the same branch twice would count as two seeds in the statistics
            raise SweepError(f"{name}(s) {twice} given more than once; give each once")
    path = resolve_config_path(config_path)
    known = scenarios_of(load_config(path, list(overrides)))
    unknown = [s for s in scenarios if s not in known]
    if unknown:
        raise SweepError(f"unknown scenario(s) {unknown}; known: {sorted(known)}")
    out = []
    for sc in scenarios:
        for s in seeds:
            ov = [*overrides, *known[sc], f"seed={int(s)}", f"online.seeds=[{int(s)}]"]
            out.append(Branch(sc, int(s), load_config(path, ov)))
    from ilcirl_core.stages import check_plant

    for sc in scenarios:  # each scenario's plants (the seeds do not change them), first
        check_plant(next(b.cfg for b in out if b.scenario == sc))
    return out


def sweep_key(branches: Sequence[Branch]) -> str:
    """Short hash naming the sweep's output folder (its branches' config hashes)."""
    ident = canonical_json([[b.scenario, b.seed, b.cfg.config_hash()] for b in branches])
    return hashlib.sha256(ident.encode()).hexdigest()[:16]
