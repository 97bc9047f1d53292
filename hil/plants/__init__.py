"""Plant models behind one step interface (:class:`hil.plants.base.Plant`)."""

from hil.plants.base import Measurement, Plant
from hil.plants.second_order import SecondOrderPlant

__all__ = ["Measurement", "Plant", "SecondOrderPlant"]
