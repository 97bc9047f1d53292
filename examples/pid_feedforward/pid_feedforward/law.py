"""PID with computed-torque feed-forward on the second-order model (3) of parafoil-hil.

With ``e = x1 - x1d`` and the integral ``z = int e dt``, the commanded torque is

    tau = Ip (x1d'' - kd e' - kp e - ki z) + x2 x (Ip x2)

so that on the nominal model ``Ip x2' + x2 x (Ip x2) = tau`` the error obeys
``e''' + kd e'' + kp e' + ki e = 0``. The gains place its three poles at ``-wn`` (twice, with
``damping`` 1) and ``-integral_pole``:
``kp = wn^2 + 2 damping wn p, kd = 2 damping wn + p, ki = wn^2 p``. The integral is clamped to
``integral_limit_rad_s`` (anti-windup). No prescribed bound: the law reports none.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil.core.controllers.base import ControllerSetup, ControlOutput


@dataclass(frozen=True)
class PidParameters:
    natural_frequency_rad_s: float = 8.0
    damping: float = 1.0
    integral_pole_rad_s: float = 2.0
    integral_limit_rad_s: float = 0.5

    def __post_init__(self) -> None:
        for name in ("natural_frequency_rad_s", "damping", "integral_limit_rad_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0 (got {getattr(self, name)})")
        if not self.integral_pole_rad_s >= 0:
            raise ValueError(f"integral_pole_rad_s must be >= 0 (got {self.integral_pole_rad_s})")


class PidFeedForward:
    """A user's law for parafoil-hil (docs/controllers.md): built from the setup, stepped per step."""

    Parameters = PidParameters

    def __init__(self, setup: ControllerSetup, parameters: PidParameters = PidParameters()) -> None:
        self.inertia = np.asarray(setup.inertia, dtype=float)
        wn, zeta, p = parameters.natural_frequency_rad_s, parameters.damping, parameters.integral_pole_rad_s
        self.kp = wn**2 + 2 * zeta * wn * p
        self.kd = 2 * zeta * wn + p
        self.ki = wn**2 * p
        self.limit = parameters.integral_limit_rad_s
        self.integral = np.zeros(3)

    def reset(self) -> None:
        self.integral = np.zeros(3)

    def step(self, t, measurement, reference, dt) -> ControlOutput:
        error = measurement.attitude - reference.attitude
        error_rate = measurement.attitude_rate - reference.rate
        self.integral = np.clip(self.integral + error * dt, -self.limit, self.limit)
        acceleration = (
            reference.acceleration - self.kd * error_rate - self.kp * error - self.ki * self.integral
        )
        rate = measurement.attitude_rate
        torque = self.inertia @ acceleration + np.cross(rate, self.inertia @ rate)
        return ControlOutput(torque, diagnostics={"integral": self.integral.copy()})
