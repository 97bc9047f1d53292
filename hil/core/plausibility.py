"""Plausibility gates: what a value must satisfy before it reaches the dynamics or the control stack.

Pure logic, no I/O; the plant server and the controller client apply it (``docs/integrity.md``,
"Plausibility gates").

- :class:`Envelope`: the physical envelope of the plant's state. A state outside it is not a
  parafoil any longer (the models are not valid there), so the run stops: ``state_nonfinite`` or
  ``state_out_of_envelope`` (:func:`state_violation`).
- :func:`delivered_torque_limit` and :func:`torque_violation`: the largest torque the actuator chain
  can deliver, and the check of one delivered torque against it (``torque_rejected``).
- :class:`MeasurementGate`: the controller's check of one measurement (attitude and rate) before the
  SMDO sees it: finite, inside the envelope, and no jump a body cannot make in the time since the
  last accepted measurement (``measurement_rejected``).
- :class:`EventThrottle`: count every rejection, record the first and then at most one event per
  second of simulated time, so that a flood cannot grow the event list without bound.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

COMMAND_CAP_NM = 1e8
"""The servo bridge's sanity cap on a commanded torque (N m per axis, 20 times the largest torque a
paper scenario commands); the bridge clips every command to it or to a lower limit."""
TORQUE_MARGIN = 1.1
"""The delivered-torque limit is this much above what the chain can put out: room for rounding, a
servo's small overshoot and the MAVLink backend's pulse-width quantisation, nothing more."""


@dataclass(frozen=True)
class Envelope:
    """The physical envelope of the plant's state (the same for both plant models).

    - ``attitude_rad``: every Euler angle (roll, pitch, yaw; the substage's too on the 9-DOF model).
      Yaw is not wrapped and adds up over turns, so the bound is 100 rad (16 turns), far beyond any
      scenario (the paper's references stay within 0.7 rad);
    - ``rate_rad_s``: every body or Euler rate. 50 rad/s is 8 turns a second; a 300 m^2 canopy
      turns at well under 1 rad/s (the paper's runs stay under 12 rad/s, the fastest a baseline
      with an unlimited torque);
    - ``speed_m_s``: the speed of the confluence point (9-DOF model): the speed of sound, beyond
      which the model's incompressible aerodynamics mean nothing (a trim glide is about 20 m/s).
    """

    attitude_rad: float = 100.0
    rate_rad_s: float = 50.0
    speed_m_s: float = 340.0


ENVELOPE = Envelope()


STATE_VIOLATIONS = (None, "state_nonfinite", "state_out_of_envelope")
"""What :func:`state_code` returns, by index: the event kinds of :mod:`hil.realtime.health`."""


@njit(cache=True)
def state_code(
    attitude: FloatArray,
    rate: FloatArray,
    velocity: FloatArray,
    attitude_limit: float,
    rate_limit: float,
    speed_limit: float,
) -> int:
    """0: inside the envelope; 1: a value is not finite; 2: outside the envelope (compiled: the
    plant checks every step)."""
    outside = False
    for v in attitude:
        if not math.isfinite(v):
            return 1
        outside = outside or abs(v) > attitude_limit
    for v in rate:
        if not math.isfinite(v):
            return 1
        outside = outside or abs(v) > rate_limit
    speed2 = 0.0
    for v in velocity:
        if not math.isfinite(v):
            return 1
        speed2 += v * v
    return 2 if outside or speed2 > speed_limit * speed_limit else 0


def state_violation(
    attitude: FloatArray, rate: FloatArray, velocity: FloatArray | None, envelope: Envelope
) -> str | None:
    """``state_nonfinite``, ``state_out_of_envelope`` or ``None`` for a state inside ``envelope``.
    ``attitude`` and ``rate``: every Euler angle and every rate of the state (both bodies of the
    9-DOF model); ``velocity``: the 9-DOF model's (``None``: the second-order model has none)."""
    code = state_code(
        attitude,
        rate,
        ZERO if velocity is None else velocity,
        envelope.attitude_rad,
        envelope.rate_rad_s,
        envelope.speed_m_s,
    )
    return STATE_VIOLATIONS[code]


ZERO = np.zeros(3)


def command_limit(*limits: float | None) -> float:
    """The limit a commanded torque is clipped to: the smallest of those given and the sanity cap."""
    return min([COMMAND_CAP_NM, *(v for v in limits if v is not None)])


def delivered_torque_limit(command_limit_Nm: float, largest_bias_Nm: float) -> float:
    """The largest torque per axis the actuator chain can deliver, with :data:`TORQUE_MARGIN`.

    The fault model (6) gives ``tau_c = eta tau + T'_e`` with ``eta`` in [0, 1] and ``tau`` clipped
    to the command limit (servos deliver at most ``K_s`` times their travel, within that), so
    ``|tau_c| <= limit + max |T'_e|``."""
    return TORQUE_MARGIN * (command_limit_Nm + abs(largest_bias_Nm))


@njit(cache=True)
def torque_code(torque: FloatArray, limit: float) -> int:
    """0: finite and within ``limit`` on every axis; 1: not finite; 2: beyond the limit."""
    beyond = False
    for v in torque:
        if not math.isfinite(v):
            return 1
        beyond = beyond or abs(v) > limit
    return 2 if beyond else 0


TORQUE_VIOLATIONS = (None, "nonfinite", "beyond_limit")


def torque_violation(torque: ArrayLike, limit: float) -> str | None:
    """``nonfinite``, ``beyond_limit`` or ``None`` for a delivered torque (per axis) within ``limit``."""
    return TORQUE_VIOLATIONS[torque_code(np.asarray(torque, np.float64), float(limit))]


@dataclass(frozen=True)
class MeasurementLimits:
    """What the controller accepts of one measurement (``attitude``, ``attitude_rate``).

    ``acceleration_rad_s2``: the largest angular acceleration a body can have:
    :data:`ACCELERATION_FACTOR` times the delivered-torque limit plus ten standard deviations of the
    disturbance torque, over the smallest principal inertia. The rate may change by at most that
    times the time since the last accepted measurement, and the attitude by at most
    ``ATTITUDE_FACTOR (|rate| + acceleration dt) dt``: what the body can do in that time.
    """

    envelope: Envelope
    acceleration_rad_s2: float

    @classmethod
    def for_plant(
        cls, inertia: np.ndarray, torque_limit_Nm: float, disturbance_std_Nm: float
    ) -> MeasurementLimits:
        smallest = float(np.linalg.eigvalsh(np.asarray(inertia, float)).min())
        acceleration = ACCELERATION_FACTOR * (torque_limit_Nm + 10.0 * disturbance_std_Nm) / smallest
        return cls(ENVELOPE, acceleration)


ACCELERATION_FACTOR = 10.0
"""Head room of the jump check over the torque's own acceleration: the 9-DOF model's aerodynamic and
joint moments add to the control torque (measured: the largest step-to-step rate change of the
paper's scenarios in process is under 1/30 of the bound with the demo's servos, and under 1/70
of it with the bridge's cap, ``tests/test_gates.py``)."""
ATTITUDE_FACTOR = 2.0
FLOOR = 1e-9  # rounding: a jump this small is always allowed


MEASUREMENT_VIOLATIONS = (
    None, "nonfinite", "attitude_bound", "rate_bound", "rate_jump", "attitude_jump", "applied_torque_bound",
)  # fmt: skip
"""What :func:`measurement_code` (the first six) and :func:`state_envelope_code` return, by index."""
APPLIED_TORQUE_BOUND = 6


@njit(cache=True)
def measurement_code(
    attitude: FloatArray,
    rate: FloatArray,
    last_attitude: FloatArray,
    last_rate: FloatArray,
    dt: float,
    attitude_limit: float,
    rate_limit: float,
    acceleration: float,
) -> int:
    """The index in :data:`MEASUREMENT_VIOLATIONS` of what is wrong with one measurement (0:
    nothing), against the last accepted one ``dt`` ago (``dt <= 0``: none, or a restarted plant,
    so only the bounds apply)."""
    for i in range(3):
        if not (math.isfinite(attitude[i]) and math.isfinite(rate[i])):
            return 1
    for i in range(3):
        if abs(attitude[i]) > attitude_limit:
            return 2
    for i in range(3):
        if abs(rate[i]) > rate_limit:
            return 3
    if dt <= 0.0:
        return 0
    reach = acceleration * dt
    for i in range(3):
        if abs(rate[i] - last_rate[i]) > reach + FLOOR:
            return 4
    for i in range(3):
        if abs(attitude[i] - last_attitude[i]) > ATTITUDE_FACTOR * (abs(last_rate[i]) + reach) * dt + FLOOR:
            return 5
    return 0


class MeasurementGate:
    """The controller's check of each measurement before the SMDO sees it (:class:`MeasurementLimits`).

    A rejected measurement leaves the last accepted one as the reference: the allowed jump grows
    with the time since, so a real body that moved while measurements were refused is accepted
    again."""

    def __init__(self, limits: MeasurementLimits) -> None:
        self.limits = limits
        self.reset()

    def reset(self) -> None:
        self._last_attitude = np.zeros(3)
        self._last_rate = np.zeros(3)
        self.last_time = 0.0
        self.started = False  # no measurement accepted yet: only the bounds apply

    def check(self, t: float, attitude: ArrayLike, rate: ArrayLike) -> str | None:
        """``None`` (accepted, and now the reference) or the reason: ``nonfinite``,
        ``attitude_bound``, ``rate_bound``, ``rate_jump``, ``attitude_jump``."""
        envelope = self.limits.envelope
        code = accept_measurement(
            np.asarray(attitude, np.float64),
            np.asarray(rate, np.float64),
            self._last_attitude,
            self._last_rate,
            t - self.last_time if self.started else 0.0,
            envelope.attitude_rad,
            envelope.rate_rad_s,
            self.limits.acceleration_rad_s2,
        )
        if code == 0:
            self.last_time, self.started = t, True
        return MEASUREMENT_VIOLATIONS[code]

    def envelope_problem(self, attitude: ArrayLike, rate: ArrayLike) -> str | None:
        """The bounds alone (no jump, no change of the reference): ``None`` or ``nonfinite``,
        ``attitude_bound``, ``rate_bound``."""
        att, w = np.asarray(attitude, np.float64), np.asarray(rate, np.float64)
        envelope = self.limits.envelope
        code = measurement_code(
            att, w, att, w, 0.0, envelope.attitude_rad, envelope.rate_rad_s, self.limits.acceleration_rad_s2
        )
        return MEASUREMENT_VIOLATIONS[code]

    def state_problem(
        self, values: FloatArray, rows: tuple[int, int, int], applied_reach: float
    ) -> str | None:
        """:meth:`envelope_problem` of a STATE's ``values`` (rows ``rows``: attitude, rate, applied
        torque), then its applied torque against ``applied_reach`` (``applied_torque_bound``): one
        compiled call (:func:`state_envelope_code`)."""
        envelope = self.limits.envelope
        code = state_envelope_code(
            values, rows[0], rows[1], rows[2], envelope.attitude_rad, envelope.rate_rad_s, applied_reach
        )
        return MEASUREMENT_VIOLATIONS[code]


@njit(cache=True)
def accept_measurement(
    attitude: FloatArray,
    rate: FloatArray,
    last_attitude: FloatArray,
    last_rate: FloatArray,
    dt: float,
    attitude_limit: float,
    rate_limit: float,
    acceleration: float,
) -> int:
    """:func:`measurement_code`; an accepted measurement (0) is copied into ``last_attitude`` and
    ``last_rate``, the reference of the next jump check."""
    code = measurement_code(
        attitude, rate, last_attitude, last_rate, dt, attitude_limit, rate_limit, acceleration
    )
    if code == 0:
        for i in range(3):
            last_attitude[i] = attitude[i]
            last_rate[i] = rate[i]
    return code


@njit(cache=True)
def state_envelope_code(
    values: FloatArray,
    attitude_row: int,
    rate_row: int,
    applied_row: int,
    attitude_limit: float,
    rate_limit: float,
    applied_reach: float,
) -> int:
    """The index in :data:`MEASUREMENT_VIOLATIONS` of what is wrong with one STATE's ``values``
    on arrival: the bounds of :func:`measurement_code` on its attitude and rate rows (no jump),
    then ``applied_torque_bound``, an applied torque beyond ``applied_reach`` on some axis (one
    that is not within it, NaN too: decoding refuses a NaN before this)."""
    attitude, rate = values[attitude_row], values[rate_row]
    code = measurement_code(attitude, rate, attitude, rate, 0.0, attitude_limit, rate_limit, 0.0)
    if code != 0:
        return code
    for i in range(3):
        if not abs(values[applied_row, i]) <= applied_reach:
            return APPLIED_TORQUE_BOUND
    return 0


@njit(cache=True)
def all_finite(values: FloatArray) -> bool:
    """Every value of ``values`` (any shape) finite: ``np.isfinite(values).all()`` in one call."""
    for x in values.flat:
        if not math.isfinite(x):
            return False
    return True


class EventThrottle:
    """Counts every occurrence; :meth:`record` says whether this one is recorded as an event: the
    first, then at most one per ``interval_s`` of simulated time (the counts go with each event)."""

    def __init__(self, interval_s: float = 1.0) -> None:
        self.interval_s = interval_s
        self.count = 0
        self.recorded = 0
        self._last: float | None = None

    def record(self, sim_time_s: float) -> bool:
        self.count += 1
        if self._last is not None and abs(sim_time_s - self._last) < self.interval_s:
            return False
        self._last = sim_time_s
        self.recorded += 1
        return True
