"""Simplified second-order attitude model of the parafoil, paper (3)/(8), SPEC section 1."""

from __future__ import annotations

import numpy as np

from hil.integration import rk4_step
from hil.plants.base import Measurement
from hil.vectors import cross


class SecondOrderPlant:
    """``dTheta/dt = w``, ``dw/dt = Ip^-1 (-w x (Ip w) + torque)``.

    ``torque`` is everything acting on the parafoil: delivered actuator torque ``tau_c`` plus the
    disturbance ``tau_d``. State ``[Theta (3), w (3)]``.
    """

    def __init__(
        self,
        inertia: np.ndarray,
        initial_attitude: np.ndarray | None = None,
        initial_rate: np.ndarray | None = None,
    ) -> None:
        self.inertia = np.asarray(inertia, dtype=float)
        self.inverse_inertia = np.linalg.inv(self.inertia)
        zeros = np.zeros(3)
        self._initial = np.concatenate(
            [
                zeros if initial_attitude is None else np.asarray(initial_attitude, float),
                zeros if initial_rate is None else np.asarray(initial_rate, float),
            ]
        )
        self.state = self._initial.copy()

    def reset(self) -> None:
        self.state = self._initial.copy()

    def derivative(self, state: np.ndarray, torque: np.ndarray) -> np.ndarray:
        """Right-hand side of (3)."""
        rate = state[3:]
        gyroscopic = cross(rate, self.inertia @ rate)
        return np.concatenate([rate, self.inverse_inertia @ (torque - gyroscopic)])

    def step(self, torque: np.ndarray, dt: float) -> None:
        self.state = rk4_step(lambda x: self.derivative(x, torque), self.state, dt)

    def measurement(self) -> Measurement:
        return Measurement(self.state[:3].copy(), self.state[3:].copy())
