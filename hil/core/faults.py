"""Actuator fault model, paper (6)-(7), with fault schedules as data (SPEC section 2).

``tau_c = eta * tau + T'_e``: ``eta`` in [0, 1] is the thermo-resistive efficiency loss of the
windings, ``T'_e`` the magnetic bias torque. A schedule is a list of segments, each valid from its
start time until the next one starts; a segment's bias is ``amplitude sin(frequency t + phase) +
offset`` (the form of (55) and (58)-(61)).
"""

from __future__ import annotations

from bisect import bisect_right
from collections import deque
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np
from annotated_types import Ge, Interval
from pydantic import ConfigDict


@dataclass(frozen=True)
class FaultSegment:
    """One piece of a fault schedule: ``eta`` and ``T'_e(t)`` from ``start_s`` on."""

    __pydantic_config__ = ConfigDict(extra="forbid", strict=True)

    start_s: Annotated[float, Ge(0)]
    efficiency: Annotated[float, Interval(ge=0, le=1)] = 1.0  # eta, (7)
    bias_amplitude_Nm: float = 0.0
    bias_frequency_rad_s: float = 0.0
    bias_phase_rad: float = 0.0
    bias_offset_Nm: float = 0.0

    def bias(self, t: float) -> float:
        """Magnetic bias torque ``T'_e(t)`` of this segment."""
        return self.bias_amplitude_Nm * np.sin(self.bias_frequency_rad_s * t + self.bias_phase_rad) + (
            self.bias_offset_Nm
        )


@dataclass(frozen=True)
class FaultSchedule:
    """A piecewise fault schedule applied to the axes in ``axes_mask`` (others stay healthy)."""

    segments: tuple[FaultSegment, ...] = field(default_factory=tuple)
    axes_mask: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))

    def __post_init__(self) -> None:
        starts = tuple(s.start_s for s in self.segments)
        if list(starts) != sorted(starts):
            raise ValueError("fault segments must be in order of start time")
        object.__setattr__(self, "_starts", starts)  # looked up every step: computed once

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(eta, T'_e)`` per axis at time ``t``."""
        index = bisect_right(self._starts, t) - 1
        if index < 0:
            return np.ones(3), np.zeros(3)
        segment = self.segments[index]
        efficiency = np.where(self.axes_mask > 0, segment.efficiency, 1.0)
        return efficiency, segment.bias(t) * self.axes_mask


class FaultyActuator:
    """Ideal actuator with the fault model (6) and an optional actuation delay of whole steps.

    ``deliver`` is called once per control step with the commanded torque; the torque delivered at
    step k is ``eta(t_k) tau_{k-N} + T'_e(t_k)`` for a delay of N steps (zero before any command).
    """

    def __init__(self, schedule: FaultSchedule, delay_steps: int = 0) -> None:
        if delay_steps < 0:
            raise ValueError("delay_steps must be >= 0")
        self.schedule = schedule
        self.delay_steps = delay_steps
        self.reset()

    def reset(self) -> None:
        self._pipeline: deque[np.ndarray] = deque([np.zeros(3)] * self.delay_steps)

    def deliver(self, t: float, commanded: np.ndarray) -> np.ndarray:
        self._pipeline.append(np.asarray(commanded, dtype=float))
        applied = self._pipeline.popleft()
        efficiency, bias = self.schedule.at(t)
        return efficiency * applied + bias
