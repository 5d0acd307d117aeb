"""The plant registry: each plant's config model, its builder and its named scenarios, by kind.

Plant modules register themselves on import with :func:`register_plant`: a config model (a
:class:`PlantConfig` with its own ``kind``) and a builder of the :class:`BatchPlant`. The
built-in ones live in :mod:`ilcirl_core.plants`; a user's own batch process is one module of
its own, outside this package, found by :func:`load_plugin_plants` (an installed package's
entry point in the group ``ilcirl.plants``, or a module named in ``ILCIRL_PLANT_MODULES``)
when :mod:`ilcirl_core.plants` is first imported. ``docs/own_plant.md`` walks through one.
"""

from __future__ import annotations

import importlib
import os
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any

from pydantic import BaseModel, ConfigDict

from ilcirl_core.plant import BatchPlant


class PlantConfig(BaseModel):
    """Base of every plant's config section (``plant:`` in the experiment config).

    Subclasses add the plant's constants (with their sources) and set ``kind`` to a
    ``Literal`` naming the plant in the registry.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: str


#: builder of a plant from its config section (the controller's model)
PlantBuilder = Callable[[Any], BatchPlant]


@dataclass(frozen=True)
class PlantEntry:
    """One registered plant: its config model, its builder and its named scenarios.

    Attributes
    ----------
    config
        The plant's :class:`PlantConfig` subclass.
    build
        ``build(plant_config) -> BatchPlant``.
    scenarios
        Named sweep scenarios: dotted config overrides (``{"paper": ()}``, ...).
    """

    config: type[PlantConfig]
    build: PlantBuilder
    scenarios: Mapping[str, tuple[str, ...]] = field(default_factory=dict)


#: the registered plants by kind; plant modules register themselves on import
_PLANTS: dict[str, PlantEntry] = {}

#: the entry-point group under which an installed package names its plant modules
ENTRY_POINT_GROUP = "ilcirl.plants"
#: the environment variable naming further plant modules (comma-separated import names)
MODULES_VARIABLE = "ILCIRL_PLANT_MODULES"


class PlantPluginError(ImportError):
    """A plant module that cannot be imported or registers no plant (one line: what, why)."""


def register_plant(
    kind: str,
    config: type[PlantConfig],
    build: PlantBuilder,
    scenarios: Mapping[str, tuple[str, ...]] | None = None,
) -> None:
    """Register a plant under ``kind`` (see :class:`PlantEntry`).

    Raises
    ------
    ValueError
        If ``config`` does not give ``kind`` as the default of its ``kind`` field, or if
        another config model is registered under ``kind`` already.
    """
    declared = config.model_fields["kind"].default if "kind" in config.model_fields else None
    if declared != kind:
        raise ValueError(
            f"plant kind {kind!r}: its config model {config.__qualname__} must declare "
            f"kind: Literal[{kind!r}] = {kind!r} (it declares {declared!r})"
        )
    known = _PLANTS.get(kind)
    if known is not None and _qualified(known.config) != _qualified(config):
        raise ValueError(
            f"plant kind {kind!r} is registered already, by {_qualified(known.config)}; "
            f"{_qualified(config)} needs a kind of its own"
        )
    _PLANTS[kind] = PlantEntry(config, build, dict(scenarios or {}))


def _qualified(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


def plugin_modules() -> list[tuple[str, str]]:
    """The plant modules to import besides the built-in ones, as ``(module, named by)``:
    the installed packages' entry points of group ``ilcirl.plants``, then the modules
    of ``ILCIRL_PLANT_MODULES``."""
    found = [
        (ep.value.split(":")[0], f"entry point {ep.name!r} of group {ENTRY_POINT_GROUP!r}")
        for ep in entry_points(group=ENTRY_POINT_GROUP)
    ]
    raw = os.environ.get(MODULES_VARIABLE, "")
    found += [(m.strip(), MODULES_VARIABLE) for m in raw.split(",") if m.strip()]
    return found


#: what :func:`load_plugin_plants` could not load, raised by :func:`check_plugin_plants`
_PLUGIN_PROBLEMS: list[PlantPluginError] = []

#: the kinds registered by the modules of :func:`plugin_modules`
_PLUGIN_KINDS: set[str] = set()


def is_plugin_kind(kind: str) -> bool:
    """Whether plant kind ``kind`` came from a plant module of the user's (an entry point
    or ``ILCIRL_PLANT_MODULES``), not from the package."""
    return kind in _PLUGIN_KINDS


def load_plugin_plants() -> list[str]:
    """Import the plant modules of :func:`plugin_modules`; return the kinds they added.

    A module that cannot be imported, fails while registering, or registers no plant is
    skipped and kept as a :class:`PlantPluginError` (naming the module, what named it and
    the cause) for :func:`check_plugin_plants`, which loading a config calls: importing
    the package never fails for it, and every command that reads a config reports it in
    one line.
    """
    added: list[str] = []
    for module, named_by in plugin_modules():
        before, imported = set(_PLANTS), module in sys.modules
        try:
            importlib.import_module(module)
        except Exception as err:
            hint = ""
            if isinstance(err, ModuleNotFoundError) and err.name == module.split(".")[0]:
                hint = " (is its folder on PYTHONPATH, or its package installed?)"
            if "/" in module or "\\" in module or module.endswith(".py"):
                hint = (
                    " (give the module's name, e.g. 'heated_tank' for heated_tank.py, with "
                    "its folder on PYTHONPATH, not a file's path)"
                )
            _PLUGIN_PROBLEMS.append(
                PlantPluginError(
                    f"plant module {module!r} ({named_by}) could not be imported: "
                    f"{type(err).__name__}: {err}{hint}"
                )
            )
            continue
        new = sorted(set(_PLANTS) - before)
        if not new and not imported:
            _PLUGIN_PROBLEMS.append(
                PlantPluginError(
                    f"plant module {module!r} ({named_by}) registered no plant: it must call "
                    "ilcirl_core.plant_registry.register_plant(kind, config, build) on import"
                )
            )
        added += new
    _PLUGIN_KINDS.update(added)
    return added


def check_plugin_plants() -> None:
    """Raise the first problem :func:`load_plugin_plants` met, if any.

    Raises
    ------
    PlantPluginError
        The module, what named it and the cause.
    """
    if _PLUGIN_PROBLEMS:
        raise _PLUGIN_PROBLEMS[0]


def registered_configs() -> list[tuple[str, type[PlantConfig]]]:
    """``(kind, config model)`` of every registered plant, in registration order."""
    return [(kind, entry.config) for kind, entry in _PLANTS.items()]


def plant_entry(kind: str) -> PlantEntry:
    """The registry entry of ``kind``.

    Raises
    ------
    KeyError
        Naming the registered kinds.
    """
    try:
        return _PLANTS[kind]
    except KeyError:
        raise KeyError(f"unknown plant kind {kind!r}; registered: {sorted(_PLANTS)}") from None


def plant_kinds() -> list[str]:
    """The registered plant kinds."""
    return sorted(_PLANTS)


def build_plant(plant_cfg: PlantConfig, overrides: Mapping[str, Any] | None = None) -> BatchPlant:
    """The plant of a config section, optionally with some of its fields replaced.

    ``overrides`` are fields of the plant's config replaced for this build (the true plant's
    model-plant mismatch, ``disturbance.plant_overrides``); the result is validated.
    """
    entry = plant_entry(plant_cfg.kind)
    if overrides:
        plant_cfg = entry.config.model_validate({**plant_cfg.model_dump(), **dict(overrides)})
    return entry.build(plant_cfg)
