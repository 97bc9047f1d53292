"""The vehicle file: channel map, limits, trims and directions of a MAVLink vehicle's servos.

Loaded with the project's config checks (errors name the file, the field and the reason).
``pwm(axis, torque)`` and ``torque(axis, pwm)`` are the mapping both ways.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

from annotated_types import Ge, Gt, Interval, Len
from pydantic import ConfigDict

from hil.config.loading import PACKAGE_DIR, data_file, load

_STRICT = ConfigDict(extra="forbid", strict=True)
VEHICLE_DIR = PACKAGE_DIR / "vehicles"
PWM = Annotated[int, Interval(ge=800, le=2200)]
# ArduPilot accepts MAV_CMD_DO_SET_SERVO only for these SERVOx_FUNCTION values (ANCHORS)
SET_SERVO_FUNCTIONS = frozenset({0, 1, 22, 23, *range(51, 67)})


@dataclass(frozen=True)
class Channel:
    __pydantic_config__ = _STRICT
    axis: Literal["roll", "pitch", "yaw"]
    servo: Annotated[int, Interval(ge=1, le=16)]
    function: Annotated[int, Ge(0)] = 1
    pwm_min: PWM = 1000
    pwm_max: PWM = 2000
    pwm_trim: PWM = 1500
    reversed: bool = False
    torque_per_us: Annotated[float, Gt(0)] = 1000.0

    def __post_init__(self) -> None:
        if not self.pwm_min < self.pwm_trim < self.pwm_max:
            raise ValueError("pwm_min < pwm_trim < pwm_max is required")


@dataclass(frozen=True)
class VehicleInfo:
    __pydantic_config__ = _STRICT
    name: str
    target_system: Annotated[int, Interval(ge=1, le=255)] = 1
    target_component: Annotated[int, Interval(ge=0, le=255)] = 1
    command: Literal["do_set_servo", "rc_override"] = "do_set_servo"
    heartbeat_timeout_s: Annotated[float, Gt(0)] = 1.5
    feedback_timeout_ms: Annotated[float, Gt(0)] = 100.0


@dataclass(frozen=True)
class Manual:
    __pydantic_config__ = _STRICT
    mode_channel: Annotated[int, Interval(ge=1, le=18)] = 5
    mode_threshold_us: PWM = 1700
    roll_channel: Annotated[int, Interval(ge=1, le=18)] = 1
    pitch_channel: Annotated[int, Interval(ge=1, le=18)] = 2
    yaw_channel: Annotated[int, Interval(ge=1, le=18)] = 4
    full_torque_Nm: Annotated[float, Gt(0)] = 1e5


@dataclass(frozen=True)
class StandInServo:
    __pydantic_config__ = _STRICT
    time_constant_s: Annotated[float, Ge(0)] = 0.004
    slew_us_per_s: Annotated[float, Gt(0)] = 2e5


@dataclass(frozen=True)
class Vehicle:
    __pydantic_config__ = _STRICT
    vehicle: VehicleInfo
    channels: Annotated[list[Channel], Len(1, 16)]
    manual: Manual = Manual()
    servo: StandInServo = StandInServo()
    source_path: str = ""

    def __post_init__(self) -> None:
        axes = [c.axis for c in self.channels]
        if len(set(axes)) != len(axes):
            raise ValueError("each axis may have one channel only")
        servos = [c.servo for c in self.channels]
        if len(set(servos)) != len(servos):
            raise ValueError("two channels use the same servo output")

    def channel(self, axis: str) -> Channel | None:
        return next((c for c in self.channels if c.axis == axis), None)

    def pwm(self, channel: Channel, torque: float) -> int:
        """Torque on the parafoil -> pulse width, clipped to the channel's limits."""
        sign = -1.0 if channel.reversed else 1.0
        value = channel.pwm_trim + sign * torque / channel.torque_per_us
        return int(round(min(max(value, channel.pwm_min), channel.pwm_max)))

    def torque(self, channel: Channel, pwm: float) -> float:
        sign = -1.0 if channel.reversed else 1.0
        return sign * (pwm - channel.pwm_trim) * channel.torque_per_us


def load_vehicle(name_or_path: str | Path) -> Vehicle:
    path = data_file(name_or_path, VEHICLE_DIR)
    from dataclasses import replace

    return replace(load(path, Vehicle), source_path=str(path))


__all__ = ["SET_SERVO_FUNCTIONS", "Channel", "Vehicle", "load_vehicle"]
