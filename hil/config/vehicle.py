"""The vehicle file: channel map, limits, trims and directions of a MAVLink vehicle's servos, and how
the bridge commands them.

Loaded with the project's config checks (errors name the file, the field and the reason).
``pwm(channel, torque)`` and ``torque(channel, pwm)`` are the mapping both ways; the bridge clamps
every pulse to the file's limits itself, since ArduPilot does not clamp MAV_CMD_DO_SET_SERVO to
``SERVOn_MIN``/``MAX``. :func:`expected_parameters` is what the flight controller must hold for the
file to be true (``hil vehicle params`` writes it as a ground-station parameter file, the bridge
checks it at start with PARAM_REQUEST_READ).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Literal

from annotated_types import Ge, Gt, Interval, Len
from pydantic import ConfigDict

from hil.config.loading import PACKAGE_DIR, data_file, load

_STRICT = ConfigDict(extra="forbid", strict=True)
VEHICLE_DIR = PACKAGE_DIR / "vehicles"
PWM = Annotated[int, Interval(ge=800, le=2200)]
RC_INPUT = Annotated[int, Interval(ge=1, le=16)]

# SERVOn_FUNCTION values on which ArduPilot accepts MAV_CMD_DO_SET_SERVO
# (AP_ServoRelayEvents::do_set_servo): none (0), RCPassThru (1), sprayer pump (22) and spinner (23),
# gripper (28), RCIN1..RCIN16 (51-66). Any other function: MAV_RESULT_FAILED and the STATUSTEXT
# "ServoRelayEvent: Channel N is already in use".
SET_SERVO_FUNCTIONS = frozenset({0, 1, 22, 23, 28, *range(51, 67)})
RC_PASSTHROUGH = 1  # SERVOn_FUNCTION 1: output n follows RC input n
RCIN_FIRST = 51  # SERVOn_FUNCTION 51..66: RCIN1..RCIN16, output follows RC input (function - 50)
COMMAND_METHODS = ("rc_override", "do_set_servo")
FEEDBACK_SOURCES = ("output_echo", "servo_position")


@dataclass(frozen=True)
class Channel:
    __pydantic_config__ = _STRICT
    axis: Literal["roll", "pitch", "yaw"]
    servo: Annotated[int, Interval(ge=1, le=32)]
    function: Annotated[int, Ge(0)] = RC_PASSTHROUGH
    pwm_min: PWM = 1100
    pwm_max: PWM = 1900
    pwm_trim: PWM = 1500
    reversed: bool = False
    torque_per_us: Annotated[float, Gt(0)] = 1000.0

    def __post_init__(self) -> None:
        if not self.pwm_min < self.pwm_trim < self.pwm_max:
            raise ValueError("pwm_min < pwm_trim < pwm_max is required")

    @property
    def rc_input(self) -> int | None:
        """The RC input whose override drives this output (``rc_override``): the output's own
        number for RCPassThru (1), N for RCIN N (50 + N); None for any other function."""
        if self.function == RC_PASSTHROUGH and self.servo <= 16:
            return self.servo
        if RCIN_FIRST <= self.function < RCIN_FIRST + 16:
            return self.function - RCIN_FIRST + 1
        return None


@dataclass(frozen=True)
class VehicleInfo:
    __pydantic_config__ = _STRICT
    name: str
    target_system: Annotated[int, Interval(ge=1, le=255)] = 1
    target_component: Annotated[int, Interval(ge=0, le=255)] = 1
    # rc_override: the vehicle returns to the pilot's RC input RC_OVERRIDE_TIME after the bridge
    # stops (the safe default); do_set_servo: the output holds its last value for ever
    command: Literal["rc_override", "do_set_servo"] = "rc_override"
    # output_echo: SERVO_OUTPUT_RAW, the pulse the flight controller writes (not a measurement);
    # servo_position: a measured position reported by the vehicle (NAMED_VALUE_FLOAT "SPOSn", us)
    feedback: Literal["output_echo", "servo_position"] = "output_echo"
    heartbeat_timeout_s: Annotated[float, Gt(0)] = 1.5
    feedback_timeout_ms: Annotated[float, Gt(0)] = 75.0  # and at least 3 granted stream intervals
    rc_channels_interval_ms: Annotated[float, Gt(0)] = 50.0
    check_parameters: bool = True  # refuse a vehicle whose SERVOn_* differ from this file
    allow_flight_inputs: bool = False  # rc_override may override RCMAP_ROLL/PITCH/THROTTLE/YAW


@dataclass(frozen=True)
class Manual:
    __pydantic_config__ = _STRICT
    mode_channel: Annotated[int, Interval(ge=1, le=18)] = 6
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
        if self.vehicle.command == "rc_override":
            for c in self.channels:
                if c.rc_input is None:
                    raise ValueError(
                        f'command = "rc_override" needs every channel on an RC input: servo {c.servo} has '
                        f"function {c.function}; use 1 (RCPassThru, servo 1-16) or 51-66 (RCIN1-16), "
                        'or command = "do_set_servo"'
                    )
            inputs = [c.rc_input for c in self.channels]
            if len(set(inputs)) != len(inputs):
                raise ValueError("two channels are driven by the same RC input")
            if self.manual.mode_channel in inputs:
                raise ValueError(
                    f"manual.mode_channel {self.manual.mode_channel} is also an overridden RC input"
                )
        else:
            for c in self.channels:
                if c.function not in SET_SERVO_FUNCTIONS:
                    raise ValueError(
                        f"servo {c.servo}: function {c.function} refuses MAV_CMD_DO_SET_SERVO on ArduPilot "
                        "(allowed: 0, 1, 22, 23, 28, 51-66)"
                    )

    def channel(self, axis: str) -> Channel | None:
        return next((c for c in self.channels if c.axis == axis), None)

    def pwm(self, channel: Channel, torque: float) -> int:
        """Torque on the parafoil -> pulse width, clamped to the channel's limits (the only clamp:
        ArduPilot passes DO_SET_SERVO and overrides through unclamped)."""
        sign = -1.0 if channel.reversed else 1.0
        value = channel.pwm_trim + sign * torque / channel.torque_per_us
        return int(round(min(max(value, channel.pwm_min), channel.pwm_max)))

    def torque(self, channel: Channel, pwm: float) -> float:
        sign = -1.0 if channel.reversed else 1.0
        return sign * (pwm - channel.pwm_trim) * channel.torque_per_us


def expected_parameters(vehicle: Vehicle) -> dict[str, float]:
    """The flight controller's parameters this vehicle file stands for: per channel
    ``SERVOn_FUNCTION``, ``MIN``, ``MAX``, ``TRIM`` and ``REVERSED``."""
    out: dict[str, float] = {}
    for c in vehicle.channels:
        p = f"SERVO{c.servo}_"
        out[p + "FUNCTION"] = float(c.function)
        out[p + "MIN"] = float(c.pwm_min)
        out[p + "MAX"] = float(c.pwm_max)
        out[p + "TRIM"] = float(c.pwm_trim)
        out[p + "REVERSED"] = 1.0 if c.reversed else 0.0
    return out


def parameter_file(vehicle: Vehicle) -> str:
    """:func:`expected_parameters` as a ground-station parameter file (``NAME,VALUE`` lines, which
    Mission Planner, QGroundControl and MAVProxy load)."""
    lines = [f"# hil vehicle params: {vehicle.vehicle.name} ({vehicle.source_path})"]
    lines += [f"{name},{value:g}" for name, value in expected_parameters(vehicle).items()]
    return "\n".join(lines) + "\n"


def load_vehicle(name_or_path: str | Path) -> Vehicle:
    path = data_file(name_or_path, VEHICLE_DIR)
    return replace(load(path, Vehicle), source_path=str(path))


__all__ = [
    "COMMAND_METHODS",
    "FEEDBACK_SOURCES",
    "SET_SERVO_FUNCTIONS",
    "Channel",
    "Vehicle",
    "expected_parameters",
    "load_vehicle",
    "parameter_file",
]
