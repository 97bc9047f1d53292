"""Attitude control laws: FPBSMC (53) and the baselines SMC (54), BSMC (56) and PBC (57)."""

from hil.controllers.base import Controller, ControlOutput, ControlStack
from hil.controllers.bsmc import BacksteppingSlidingMode, BsmcGains
from hil.controllers.fpbsmc import FpbsmcGains, PrescribedPerformanceBacksteppingSlidingMode
from hil.controllers.pbc import PbcGains, PrescribedPerformanceBackstepping
from hil.controllers.smc import SlidingMode, SmcGains

CONTROLLERS = {
    "fpbsmc": PrescribedPerformanceBacksteppingSlidingMode,
    "smc": SlidingMode,
    "bsmc": BacksteppingSlidingMode,
    "pbc": PrescribedPerformanceBackstepping,
}

__all__ = [
    "CONTROLLERS",
    "BacksteppingSlidingMode",
    "BsmcGains",
    "ControlOutput",
    "ControlStack",
    "Controller",
    "FpbsmcGains",
    "PbcGains",
    "PrescribedPerformanceBackstepping",
    "PrescribedPerformanceBacksteppingSlidingMode",
    "SlidingMode",
    "SmcGains",
]
