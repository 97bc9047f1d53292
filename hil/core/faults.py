"""Actuator fault model, paper (6)-(7), with fault schedules as data (SPEC section 2).

``tau_c = eta * tau + T'_e``: ``eta`` in [0, 1] is the thermo-resistive efficiency loss of the
windings, ``T'_e`` the magnetic bias torque. A schedule is a list of segments, each valid from its
start time until the next one starts; a segment's bias is ``amplitude sin(frequency t + phase) +
offset`` (the form of (55) and (58)-(61)).

The schedule, the actuation delay and (6) are compiled kernels over records: a table of segments
(``FAULT_SEGMENT``) and a delay line (``DELAY_LINE`` with its buffer). :class:`FaultSchedule` and
:class:`FaultyActuator` call them once per step, the batch simulator (:mod:`hil.sim.batch`) once
per member and step: one definition of the fault model.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np
from annotated_types import Ge, Interval
from numba import njit
from numpy.typing import NDArray
from pydantic import ConfigDict

FloatArray = NDArray[np.float64]
RecordArray = NDArray[np.void]  # records of a structured dtype; one of them is an ``np.record``

# one segment of a schedule; a table is padded with segments that never start (start = inf)
FAULT_SEGMENT = np.dtype(
    [
        ("start", np.float64),
        ("efficiency", np.float64),  # eta, (7)
        ("bias_amplitude", np.float64),
        ("bias_frequency", np.float64),
        ("bias_phase", np.float64),
        ("bias_offset", np.float64),
    ],
    align=True,
)
# the actuation delay of whole steps: its length and how many commands went in so far; the
# buffer beside it holds the last ``delay_steps + 1`` commands, a ring indexed by the count
DELAY_LINE = np.dtype([("delay_steps", np.int64), ("count", np.int64)], align=True)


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
        bias: float = self.bias_amplitude_Nm * np.sin(self.bias_frequency_rad_s * t + self.bias_phase_rad) + (
            self.bias_offset_Nm
        )
        return bias


def segment_table(segments: Sequence[FaultSegment], size: int | None = None) -> np.ndarray:
    """The ``FAULT_SEGMENT`` records of ``segments``, padded to ``size`` with segments that never start."""
    table = np.zeros(max(len(segments), size or 0), FAULT_SEGMENT)
    table["start"] = math.inf
    table["efficiency"] = 1.0
    for row, s in zip(table, segments, strict=False):
        row["start"], row["efficiency"] = s.start_s, s.efficiency
        row["bias_amplitude"], row["bias_frequency"] = s.bias_amplitude_Nm, s.bias_frequency_rad_s
        row["bias_phase"], row["bias_offset"] = s.bias_phase_rad, s.bias_offset_Nm
    return table


@njit(cache=True)
def fault_at(
    segments: RecordArray, axes_mask: FloatArray, t: float, efficiency: FloatArray, bias: FloatArray
) -> None:
    """``eta`` and ``T'_e`` of (6)-(7) per axis at ``t`` into ``efficiency`` and ``bias``: the last
    segment started by ``t`` (segments in order of start), on the masked axes; healthy before any."""
    index = -1
    for s in range(segments.shape[0]):
        if segments[s].start <= t:
            index = s
    for i in range(3):
        efficiency[i] = 1.0
        bias[i] = 0.0
    if index >= 0:
        seg = segments[index]
        b = seg.bias_amplitude * math.sin(seg.bias_frequency * t + seg.bias_phase) + seg.bias_offset
        for i in range(3):
            if axes_mask[i] > 0:
                efficiency[i] = seg.efficiency
            bias[i] = b * axes_mask[i]


@njit(cache=True)
def delay_line_step(line: np.record, buffer: FloatArray, command: FloatArray, applied: FloatArray) -> None:
    """Put ``command`` into the delay line; write the command of ``delay_steps`` steps ago into
    ``applied`` (zero before there is one)."""
    depth = line.delay_steps
    k = line.count
    write = k % (depth + 1)
    for i in range(3):
        buffer[write, i] = command[i]
    read = (k - depth) % (depth + 1)
    for i in range(3):
        applied[i] = buffer[read, i] if k >= depth else 0.0
    line.count = k + 1


@njit(cache=True)
def faulty_delivery(
    segments: RecordArray,
    axes_mask: FloatArray,
    line: np.record,
    buffer: FloatArray,
    t: float,
    command: FloatArray,
    efficiency: FloatArray,
    bias: FloatArray,
    delivered: FloatArray,
) -> None:
    """The fault model (6) behind the actuation delay: ``tau_c = eta(t) tau_{k-N} + T'_e(t)``, with
    ``eta`` and ``T'_e`` written into ``efficiency`` and ``bias``."""
    delay_line_step(line, buffer, command, delivered)
    fault_at(segments, axes_mask, t, efficiency, bias)
    for i in range(3):
        delivered[i] = efficiency[i] * delivered[i] + bias[i]


@njit(cache=True)
def _faulty_block(
    segments: RecordArray,
    axes_mask: FloatArray,
    line: RecordArray,
    buffer: FloatArray,
    t: float,
    command: FloatArray,
    efficiency: FloatArray,
    bias: FloatArray,
    delivered: FloatArray,
) -> None:
    """:func:`faulty_delivery` for a block's one-element delay-line record."""
    faulty_delivery(segments, axes_mask, line[0], buffer, t, command, efficiency, bias, delivered)


@dataclass(frozen=True)
class FaultSchedule:
    """A piecewise fault schedule applied to the axes in ``axes_mask`` (others stay healthy)."""

    segments: tuple[FaultSegment, ...] = field(default_factory=tuple)
    axes_mask: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    # the kernel's records, made once by __post_init__ (looked up every step)
    table: np.ndarray = field(init=False, repr=False, compare=False)
    mask: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        starts = [s.start_s for s in self.segments]
        if starts != sorted(starts):
            raise ValueError("fault segments must be in order of start time")
        object.__setattr__(self, "table", segment_table(self.segments, 1))
        object.__setattr__(self, "mask", np.ascontiguousarray(self.axes_mask, dtype=float))

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(eta, T'_e)`` per axis at time ``t`` (:func:`fault_at`)."""
        efficiency, bias = np.empty(3), np.empty(3)
        fault_at(self.table, self.mask, float(t), efficiency, bias)
        return efficiency, bias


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
        self.line = np.zeros(1, DELAY_LINE)
        self.line["delay_steps"] = self.delay_steps
        self.buffer = np.zeros((self.delay_steps + 1, 3))
        self._efficiency, self._bias = np.empty(3), np.empty(3)

    def deliver(self, t: float, commanded: np.ndarray) -> np.ndarray:
        delivered = np.empty(3)
        _faulty_block(
            self.schedule.table, self.schedule.mask, self.line, self.buffer, float(t),
            np.asarray(commanded, dtype=float), self._efficiency, self._bias, delivered,
        )  # fmt: skip
        return delivered
