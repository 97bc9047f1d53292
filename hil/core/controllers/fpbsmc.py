"""Finite-time prescribed performance backstepping sliding mode control (FPBSMC), paper (31)-(53).

    e1   = x1 - x1d,   eps1 = T(e1/F(t)),   deps1/dt = kappa (de1/dt - e1 gamma)
    eps2 = c eps1 + deps1/dt                                          virtual control (36)
    S    = alpha2 eps1 + eps2 + beta2 sig^(p2/q2)(eps1)               sliding surface (39)
    tau  = Ip kappa^-1 [ -(alpha2 + c) deps1 - dkappa de1 + kappa d2x1d + dkappa e1 gamma
                         + kappa de1 gamma + kappa e1 dgamma
                         - beta2 (p2/q2) |eps1|^(p2/q2 - 1) deps1 - lambda S - mu sat(S) ]
           + x2 x (Ip x2)                                            (53), SPEC section 5

The observer compensation ``- D_hat`` (E1) is applied by :class:`~hil.core.controllers.base.ControlStack`.
With it, ``dS/dt = -lambda S - mu sat(S) + kappa Ip^-1 (D - D_hat)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import numpy as np
from annotated_types import Gt, Interval
from pydantic import ConfigDict

from hil.core.controllers.base import ControlOutput, TrackingLaw, gyroscopic_torque
from hil.core.performance import BreachPolicy, FiniteTimePerformance
from hil.core.references import ReferenceSample
from hil.core.switching import saturation, sig_power


@dataclass(frozen=True)
class FpbsmcGains:
    """FPBSMC gains (Table I; Table II changes ``c`` to 1 and ``P_Tf`` to 0.0012 rad)."""

    __pydantic_config__ = ConfigDict(extra="forbid", strict=True)

    c: Annotated[float, Gt(0)] = 2.0
    alpha2: Annotated[float, Gt(0)] = 60.0
    beta2: Annotated[float, Gt(0)] = 40.0
    p2: Annotated[int, Gt(0)] = 13
    q2: Annotated[int, Gt(0)] = 9
    lambda_: Annotated[float, Gt(0)] = 60.0
    mu: Annotated[float, Gt(0)] = 10.0
    P0: Annotated[float, Gt(0)] = 0.1  # F0, rad
    P_Tf: Annotated[float, Gt(0)] = 0.002  # F_Tf, rad
    Tf: Annotated[float, Gt(0)] = 1.5  # s
    v: Annotated[float, Interval(gt=0, lt=1)] = 0.45
    sigma: Annotated[float, Interval(gt=0, le=1)] = 1.0
    boundary_layer: Annotated[float, Gt(0)] = 0.01  # Phi of sat(S); E4: not given, our choice
    breach_margin: Annotated[float, Interval(gt=0, lt=0.5)] = 1e-3
    breach_policy: BreachPolicy = "reset"  # SPEC 9: see hil.core.performance.Funnel

    def __post_init__(self) -> None:
        if self.p2 % 2 == 0 or self.q2 % 2 == 0 or not (1 < self.p2 / self.q2 < 2):
            raise ValueError("FPBSMC needs p2, q2 odd with 1 < p2/q2 < 2")
        if not self.alpha2 > 1.0 / (2.0 * self.lambda_) + 1.0:
            raise ValueError("FPBSMC stability (52) needs alpha2 > 1/(2 lambda) + 1")
        if not self.P0 > self.P_Tf:
            raise ValueError("FPBSMC needs P0 > P_Tf")

    @property
    def performance(self) -> FiniteTimePerformance:
        return FiniteTimePerformance(self.P0, self.P_Tf, self.Tf, self.v)


class PrescribedPerformanceBacksteppingSlidingMode(TrackingLaw[FpbsmcGains]):
    """FPBSMC law (53) on a :class:`~hil.core.performance.Funnel` of ``F(t)`` (26)."""

    name = "fpbsmc"

    def law(
        self,
        t: float,
        rate: np.ndarray,
        error: np.ndarray,
        error_rate: np.ndarray,
        reference: ReferenceSample,
    ) -> ControlOutput:
        g = self.gains
        x2, e1, de1 = rate, error, error_rate
        assert self.funnel is not None, "FPBSMC gains define F(t): the law always has a funnel"
        tr, width = self.funnel.evaluate(t, e1, de1)
        eps1, deps1, kappa, gamma = tr.epsilon, tr.epsilon_rate, tr.kappa, tr.gamma
        exponent = g.p2 / g.q2
        surface = g.alpha2 * eps1 + (g.c * eps1 + deps1) + g.beta2 * sig_power(eps1, exponent)
        bracket = (
            -(g.alpha2 + g.c) * deps1
            - tr.kappa_rate * de1
            + kappa * reference.acceleration
            + tr.kappa_rate * e1 * gamma
            + kappa * de1 * gamma
            + kappa * e1 * tr.gamma_rate
            - g.beta2 * exponent * np.abs(eps1) ** (exponent - 1.0) * deps1
            - g.lambda_ * surface
            - g.mu * saturation(surface, g.boundary_layer)
        )
        torque = self.inertia @ (bracket / kappa) + gyroscopic_torque(self.inertia, x2)
        return ControlOutput(
            torque=torque,
            disturbance_estimate=np.zeros(3),
            bound=width,
            breached=tr.breached,
            diagnostics={"epsilon": eps1, "surface": surface},
        )
