"""Plant models behind one step interface (:class:`hil.core.plants.base.Plant`)."""

from hil.core.plants.base import Measurement, Plant
from hil.core.plants.second_order import SecondOrderPlant

__all__ = ["Measurement", "Plant", "SecondOrderPlant"]
