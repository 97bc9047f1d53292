"""The plant step interface shared by the second-order and the 9-DOF models.

A plant holds its state, advances it by one fixed step with the torque on the parafoil held over
the step, and offers a :class:`Measurement`: what a controller may see. The plant server steps the
same objects in real time or in lockstep.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

REPORT = ("attitude", "attitude_rate", "body_rate", "substage_attitude", "position", "velocity")
"""What a plant reports of its state, in this order (``Plant.report``): the first rows of the STATE
layout (:data:`hil.io.protocol.FIELDS`), the plant server's ground truth of each step."""


@dataclass(frozen=True)
class Measurement:
    """What the controller sees of the plant: parafoil attitude and its rate (roll, pitch, yaw).

    ``attitude_rate`` is the time derivative of ``attitude`` (for the second-order model, paper (3),
    it equals the body rate ``w_p``).
    """

    attitude: np.ndarray
    attitude_rate: np.ndarray


class Plant(Protocol):
    """One plant block: explicit state, one fixed step, a measurement."""

    state: np.ndarray

    def reset(self) -> None:
        """Return to the initial state."""

    def step(self, torque: np.ndarray, dt: float) -> None:
        """Advance by ``dt`` with ``torque`` (N m, on the parafoil, roll/pitch/yaw) held."""

    def measurement(self) -> Measurement:
        """The current measurement."""

    def report(self, out: np.ndarray) -> None:
        """The :data:`REPORT` rows of the current state into ``out`` rows 0-5 (one compiled call)."""

    def advance_checked(self, torque: np.ndarray, tau_d: np.ndarray, dt: float, limits: np.ndarray) -> int:
        """``step(torque + tau_d, dt)`` in place, then the envelope code of the new state
        (:func:`hil.core.plausibility.state_code`; ``limits``: attitude, rate, speed)."""
