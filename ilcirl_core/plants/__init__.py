"""Plant implementations of the :class:`ilcirl_core.plant.BatchPlant` interface.

Each module registers its plant (config model, builder, sweep scenarios) on import. The
built-in ones are imported here, then the plant modules of installed packages and of
``ILCIRL_PLANT_MODULES`` (:func:`ilcirl_core.plant_registry.load_plugin_plants`);
:data:`PlantConfigs` is the union of all their config models, discriminated by ``kind``.
"""

from typing import TYPE_CHECKING, Annotated, Any, Union

from pydantic import Discriminator, Tag

from ilcirl_core.plant_registry import PlantConfig, load_plugin_plants, registered_configs
from ilcirl_core.plants.batch_reactor import BatchReactorConfig, make_batch_reactor
from ilcirl_core.plants.photo_production import PhotoProductionConfig, make_photo_production

#: the kind a plant section without ``kind`` is read as (the paper's reactor)
DEFAULT_KIND = "batch_reactor"

load_plugin_plants()  # the plant modules outside this package, before the union is built


def _plant_kind(value: Any) -> str:
    """The ``kind`` of a raw plant section or of a plant config (the reactor if absent)."""
    if isinstance(value, dict):
        return str(value.get("kind", DEFAULT_KIND))
    return str(getattr(value, "kind", DEFAULT_KIND))


if TYPE_CHECKING:
    PlantConfigs = PlantConfig
else:
    #: the config models of the registered plants, a union discriminated by ``kind``
    PlantConfigs = Annotated[
        Union[tuple(Annotated[config, Tag(kind)] for kind, config in registered_configs())],  # noqa: UP007
        Discriminator(_plant_kind),
    ]

__all__ = [
    "DEFAULT_KIND",
    "BatchReactorConfig",
    "PhotoProductionConfig",
    "PlantConfigs",
    "make_batch_reactor",
    "make_photo_production",
]
