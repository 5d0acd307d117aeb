"""Plant implementations of the :class:`ilcirl_core.plant.BatchPlant` interface."""

from ilcirl_core.plants.batch_reactor import make_batch_reactor

__all__ = ["make_batch_reactor"]
