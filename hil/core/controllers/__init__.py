"""Attitude control laws: FPBSMC (53) and the baselines SMC (54), BSMC (56) and PBC (57)."""

from hil.core.controllers.base import Controller, ControlOutput, ControlStack
from hil.core.controllers.bsmc import BacksteppingSlidingMode, BsmcGains
from hil.core.controllers.fpbsmc import FpbsmcGains, PrescribedPerformanceBacksteppingSlidingMode
from hil.core.controllers.pbc import PbcGains, PrescribedPerformanceBackstepping
from hil.core.controllers.smc import SlidingMode, SmcGains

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
