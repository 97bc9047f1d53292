"""Prescribed performance backstepping control (PBC) baseline, paper (57) with erratum E2.

    rho(t) = (rho0 - rho_inf) exp(-l2 t) + rho_inf
    e4  = x1 - x1d,  eps' = T(e4/rho),  kappa' = (dT/de')/rho,  gamma' = (drho/dt)/rho
    x2d = dx1d/dt + gamma' e4 - k4 eps'/kappa'
    e4' = x2 - x2d
    tau3 = Ip (dx2d/dt - kappa' eps' - k5 e4') + x2 x (Ip x2)

so that ``V = eps'^2/2 + e4'^2/2`` has ``dV/dt = -k4 eps'^2 - k5 e4'^2`` on the nominal plant.
``dx2d/dt = d2x1d + dgamma' e4 + gamma' de4 - k4 [(de4 - e4 gamma') - eps' dkappa'/kappa'^2]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import numpy as np
from annotated_types import Gt, Interval
from pydantic import ConfigDict

from hil.core.controllers.base import ControlOutput, TrackingLaw, gyroscopic_torque
from hil.core.performance import BreachPolicy, ExponentialPerformance
from hil.core.references import ReferenceSample


@dataclass(frozen=True)
class PbcGains:
    """PBC gains (Table I: ``k4 8, k5 12, rho_inf 0.002``; Table II: ``k4 10, k5 10, rho_inf 0.005``)."""

    __pydantic_config__ = ConfigDict(extra="forbid", strict=True)

    k4: Annotated[float, Gt(0)] = 8.0
    k5: Annotated[float, Gt(0)] = 12.0
    rho0: Annotated[float, Gt(0)] = 0.1
    rho_inf: Annotated[float, Gt(0)] = 0.002
    l2: Annotated[float, Gt(0)] = 1.0
    sigma: Annotated[float, Interval(gt=0, le=1)] = 1.0
    breach_margin: Annotated[float, Interval(gt=0, lt=0.5)] = 1e-3
    breach_policy: BreachPolicy = "reset"  # SPEC 9: see hil.core.performance.Funnel

    @property
    def performance(self) -> ExponentialPerformance:
        return ExponentialPerformance(self.rho0, self.rho_inf, self.l2)


class PrescribedPerformanceBackstepping(TrackingLaw[PbcGains]):
    name = "pbc"

    def law(
        self,
        t: float,
        rate: np.ndarray,
        error: np.ndarray,
        error_rate: np.ndarray,
        reference: ReferenceSample,
    ) -> ControlOutput:
        g = self.gains
        x2, e4, de4 = rate, error, error_rate
        assert self.funnel is not None, "PBC gains define rho(t): the law always has a funnel"
        tr, width = self.funnel.evaluate(t, e4, de4)
        eps, kappa, gamma = tr.epsilon, tr.kappa, tr.gamma
        virtual_rate = reference.rate + gamma * e4 - g.k4 * eps / kappa
        virtual_acceleration = (
            reference.acceleration
            + tr.gamma_rate * e4
            + gamma * de4
            - g.k4 * ((de4 - e4 * gamma) - eps * tr.kappa_rate / kappa**2)
        )
        rate_error = x2 - virtual_rate
        inner = virtual_acceleration - kappa * eps - g.k5 * rate_error
        torque = self.inertia @ inner + gyroscopic_torque(self.inertia, x2)
        return ControlOutput(
            torque, np.zeros(3), bound=width, breached=tr.breached, diagnostics={"epsilon": eps}
        )
