"""Backstepping sliding mode control (BSMC) baseline, paper (56).

    e3 = x1 - x1d,  x2d = -k1 e3 + dx1d/dt,  e3' = x2 - x2d,  s3 = l1 e3 + e3'
    tau2 = Ip (-k2 s3 - k3 sign(s3) - (k1 + l1) de3/dt + d2x1d/dt2 - e3) + x2 x (Ip x2)

which gives ``ds3/dt = -k2 s3 - k3 sign(s3) - e3`` on the nominal plant.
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
class BsmcGains:
    """BSMC gains (Table I: ``k1 0.8``; Table II: ``k1 0.5``; both ``k2 50, k3 5, l1 50``)."""

    __pydantic_config__ = ConfigDict(extra="forbid", strict=True)

    k1: Annotated[float, Gt(0)] = 0.8
    k2: Annotated[float, Gt(0)] = 50.0
    k3: Annotated[float, Ge(0)] = 5.0
    l1: Annotated[float, Gt(0)] = 50.0


class BacksteppingSlidingMode(TrackingLaw[BsmcGains]):
    name = "bsmc"

    def law(
        self,
        t: float,
        rate: np.ndarray,
        error: np.ndarray,
        error_rate: np.ndarray,
        reference: ReferenceSample,
    ) -> ControlOutput:
        g = self.gains
        x2, e3, de3 = rate, error, error_rate
        virtual_rate = -g.k1 * e3 + reference.rate
        s3 = g.l1 * e3 + (x2 - virtual_rate)
        inner = -g.k2 * s3 - g.k3 * np.sign(s3) - (g.k1 + g.l1) * de3 + reference.acceleration - e3
        torque = self.inertia @ inner + gyroscopic_torque(self.inertia, x2)
        return ControlOutput(torque, np.zeros(3), diagnostics={"surface": s3})
