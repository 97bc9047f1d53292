"""Conventional sliding mode control, paper (54), used for the fault-model test (IV-A2).

e2 = x1 - x1d,  s2 = w e2 + de2/dt
tau1 = Ip (-k s2 - k' sign(s2) - w de2/dt + d2x1d/dt2) + x2 x (Ip x2)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import numpy as np
from annotated_types import Ge, Gt
from pydantic import ConfigDict

from hil.core.controllers.base import ControlOutput, TrackingLaw, gyroscopic_torque
from hil.core.references import ReferenceSample


@dataclass(frozen=True)
class SmcGains:
    """SMC gains of IV-A2: ``k = 30, w = 50, k' = 1``."""

    __pydantic_config__ = ConfigDict(extra="forbid", strict=True)

    k: Annotated[float, Gt(0)] = 30.0
    w: Annotated[float, Gt(0)] = 50.0
    k_switch: Annotated[float, Ge(0)] = 1.0  # k'


class SlidingMode(TrackingLaw[SmcGains]):
    name = "smc"

    def law(
        self,
        t: float,
        rate: np.ndarray,
        error: np.ndarray,
        error_rate: np.ndarray,
        reference: ReferenceSample,
    ) -> ControlOutput:
        g = self.gains
        x2, e2, de2 = rate, error, error_rate
        s2 = g.w * e2 + de2
        inner = -g.k * s2 - g.k_switch * np.sign(s2) - g.w * de2 + reference.acceleration
        torque = self.inertia @ inner + gyroscopic_torque(self.inertia, x2)
        return ControlOutput(torque, np.zeros(3), diagnostics={"surface": s2})
