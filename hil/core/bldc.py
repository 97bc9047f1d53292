"""Brushless-DC servo emulator: the digital servo of paper Fig. 2, with the fault model (4)-(7).

One servo channel per controlled axis. A torque command ``tau`` on the parafoil becomes a servo
output-angle command ``theta_d = tau / K_s`` (``K_s``: torque on the parafoil per radian of servo
output, the lever and line geometry), clipped to the servo's travel. The servo then runs:

- **position controller** (the servo's own, at the substep rate): PD on the potentiometer feedback
  ``u_f`` and the motor speed, plus a feed-forward of the nominal load, giving the desired
  electromagnetic torque ``T_ed``. Gains follow from the stated bandwidth ``f_bw`` and damping
  ``zeta`` of the output-angle loop: ``J_out w^2 = k_L + N Kp``, ``2 zeta w J_out = B_out + N Kd``
  with ``J_out = N^2 J``, ``B_out = N^2 B_v``;
- **driver**, voltage mode calibrated at the nominal resistance: ``V = R0 T_ed / k_t + k_e Omega``,
  clipped to the supply;
- **average-value BLDC motor** (paper (4)-(5)): ``L di/dt = V - R i - k_e Omega``, ``T_e = k_t i``,
  ``J dOmega/dt = T_e + T_field - T_L / N - B_v Omega``; the power balance (4) holds by
  construction of the average-value model (``e i = k_e Omega i = T_e Omega``);
- **gearbox** ``N`` and the line load ``T_L = k_L theta`` on the output ``theta = motor angle / N``;
- **potentiometer**: ``u_f`` = ``theta`` quantised to ``pot_bits`` over the travel.

The delivered torque is ``K_s theta`` (what the deflection produces on the parafoil) and then the
scheduled fault (6): ``tau_c = eta tau + T'_e`` with ``eta``, ``T'_e`` from the scenario's schedule.
With ``dynamics = "ideal"`` the servo is exact (``theta = theta_d``, no travel limit), so the
delivered torque is exactly ``eta tau + T'_e``: (55), (58)-(61) reproduce to the last bit.

Physical fault causes (``fault_source = "physical"``) instead of the schedule:

- winding temperature ``T_w`` raises the resistance ``R = R0 (1 + alpha (T_w - T0))``; the driver,
  calibrated at ``R0``, then gets ``T_er = (R0 / R) T_ed``: ``eta = T_er / T_ed = R0 / R`` (7);
- an external magnetic field adds a torque ``T_field`` on the rotor: the bias of (6).

A position loop hides much of a motor-level ``eta`` (it is a feedback loop); what remains at the
parafoil is measured, not assumed (``tests/test_bldc.py``, ``docs/servo.md``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
from annotated_types import Ge, Gt, Interval
from numba import njit
from numpy.typing import NDArray
from pydantic import ConfigDict

from hil.core.faults import FaultyActuator, faulty_delivery

FloatArray = NDArray[np.float64]
RecordArray = NDArray[np.void]  # records of a structured dtype; one of them is an ``np.record``

_STRICT = ConfigDict(extra="forbid", strict=True)
COPPER_ALPHA = 0.00393  # 1/K, temperature coefficient of copper resistance


@dataclass(frozen=True)
class ServoConfig:
    """One servo channel (defaults: a 48 V BLDC servo with a 10:1 gearbox and a 40 Hz loop)."""

    __pydantic_config__ = _STRICT
    dynamics: Literal["bldc", "ideal"] = "bldc"
    fault_source: Literal["schedule", "physical"] = "schedule"
    effectiveness_Nm_per_rad: Annotated[float, Gt(0)] = 4.0e5  # K_s, torque on the parafoil
    travel_rad: Annotated[float, Gt(0)] = 1.0  # +- output travel
    resistance_ohm: Annotated[float, Gt(0)] = 0.5  # R0 at T0
    inductance_H: Annotated[float, Gt(0)] = 2.0e-4
    torque_constant_Nm_A: Annotated[float, Gt(0)] = 0.05  # k_t (= k_e in SI)
    rotor_inertia_kg_m2: Annotated[float, Gt(0)] = 2.0e-5
    viscous_friction_Nm_s: Annotated[float, Ge(0)] = 1.0e-5
    supply_V: Annotated[float, Gt(0)] = 48.0
    gear_ratio: Annotated[float, Gt(0)] = 10.0
    load_stiffness_Nm_rad: Annotated[float, Ge(0)] = 5.0  # k_L at the output
    bandwidth_hz: Annotated[float, Gt(0)] = 40.0
    damping_ratio: Annotated[float, Gt(0)] = 0.9
    pot_bits: Annotated[int, Interval(ge=4, le=24)] = 12
    substeps: Annotated[int, Interval(ge=1, le=1000)] = 20  # per control step
    reference_temperature_C: float = 25.0
    winding_temperature_C: float = 25.0  # physical source: constant winding temperature
    field_torque_Nm: float = 0.0  # physical source: constant rotor torque from an external field

    def gains(self) -> tuple[float, float]:
        """``(Kp, Kd)`` of the position loop from the stated bandwidth and damping."""
        n = self.gear_ratio
        j_out = n * n * self.rotor_inertia_kg_m2
        b_out = n * n * self.viscous_friction_Nm_s
        w = 2.0 * math.pi * self.bandwidth_hz
        kp = (j_out * w * w - self.load_stiffness_Nm_rad) / n
        kd = (2.0 * self.damping_ratio * w * j_out - b_out) / n
        if kp <= 0 or kd < 0:
            raise ValueError("servo bandwidth too low for its load and friction")
        return kp, kd

    def efficiency_from_temperature(self, temperature_C: float) -> float:
        """``eta = R0 / R(T)`` for a voltage-mode driver calibrated at ``R0`` (paper (7))."""
        return 1.0 / (1.0 + COPPER_ALPHA * (temperature_C - self.reference_temperature_C))


# one servo channel as the compiled step sees it: its geometry, the motor, gearbox and potentiometer
# of its config, the position-loop gains, and the winding resistance and rotor field torque of the
# run (``R0`` and 0, or with ``fault_source = "physical"``, ``R(T_w)`` and ``T_field``)
SERVO_CHANNEL = np.dtype(
    [
        ("ideal", np.bool_),  # dynamics = "ideal": theta = theta_d, the torque passes unchanged
        ("effectiveness", np.float64),  # K_s, torque on the parafoil per radian of output
        ("travel", np.float64),
        ("substeps", np.int64),
        ("nominal_resistance", np.float64),  # R0, the driver's calibration
        ("resistance", np.float64),  # R in the run
        ("field_torque", np.float64),  # T_field in the run
        ("inductance", np.float64),
        ("torque_constant", np.float64),  # k_t = k_e
        ("rotor_inertia", np.float64),
        ("viscous_friction", np.float64),
        ("supply", np.float64),
        ("gear_ratio", np.float64),
        ("load_stiffness", np.float64),
        ("kp", np.float64),
        ("kd", np.float64),
        ("pot_quantum", np.float64),  # one potentiometer count, rad
        ("max_substep", np.float64),  # the longest substep the integration takes, s
        ("settle_span", np.float64),  # of a longer period only its last this many seconds are run
    ],
    align=True,
)
# one channel's state: the motor (current, speed, angle) and what the bridge reports of its last
# period (output-angle command and output angle, the measured T_er / T_ed)
SERVO_STATE = np.dtype(
    [
        ("current", np.float64),
        ("speed", np.float64),
        ("motor_angle", np.float64),
        ("command", np.float64),
        ("angle", np.float64),
        ("motor_efficiency", np.float64),
    ],
    align=True,
)


def servo_channel(config: ServoConfig) -> np.ndarray:
    """The ``SERVO_CHANNEL`` record of one config (a one-element array)."""
    rec = np.zeros(1, SERVO_CHANNEL)
    rec["ideal"] = config.dynamics == "ideal"
    rec["effectiveness"] = config.effectiveness_Nm_per_rad
    rec["travel"] = config.travel_rad
    rec["substeps"] = config.substeps
    rec["nominal_resistance"] = config.resistance_ohm
    rec["resistance"] = config.resistance_ohm
    if config.fault_source == "physical":
        rec["resistance"] = config.resistance_ohm / config.efficiency_from_temperature(
            config.winding_temperature_C
        )
        rec["field_torque"] = config.field_torque_Nm
    kp, kd = config.gains()
    rec["inductance"] = config.inductance_H
    rec["torque_constant"] = config.torque_constant_Nm_A
    rec["rotor_inertia"] = config.rotor_inertia_kg_m2
    rec["viscous_friction"] = config.viscous_friction_Nm_s
    rec["supply"] = config.supply_V
    rec["gear_ratio"] = config.gear_ratio
    rec["load_stiffness"] = config.load_stiffness_Nm_rad
    rec["kp"], rec["kd"] = kp, kd
    rec["pot_quantum"] = 2.0 * config.travel_rad / (2**config.pot_bits)
    rec["max_substep"] = max_substep(config, float(rec["resistance"][0]), kd)
    rec["settle_span"] = settle_span(config)
    return rec


def settle_span(config: ServoConfig) -> float:
    """How long a servo on one command takes to settle, generously: 0.25 s, or 20 time constants
    of the position loop, or five full slews across the travel at the no-load speed, whichever is
    longest (defaults: 0.25 s against 88 ms and 104 ms). Of a longer period the servo runs only
    its last ``settle_span`` seconds: the state it ends in is the same, and one call costs at most
    ``settle_span / max_substep`` substeps (2,500 with the defaults, about 10 ms for three channels)
    whatever the gap."""
    w = 2.0 * math.pi * config.bandwidth_hz
    no_load_speed = config.supply_V / config.torque_constant_Nm_A / config.gear_ratio  # output, rad/s
    slew = 2.0 * config.travel_rad / no_load_speed
    return max(0.25, 20.0 / (config.damping_ratio * w), 5.0 * slew)


def max_substep(config: ServoConfig, resistance: float, kd: float) -> float:
    """The longest substep that keeps the explicit RK4 and the servo's sampled loop stable and
    accurate: a quarter of the fastest time constant of the chain, the electrical ``L / R``, the
    speed loop's ``N J / Kd`` and the position loop's ``1 / (2 pi f_bw)``.

    RK4 is stable for ``|lambda h| < 2.78`` on a real pole; at a quarter of the time constant the
    step is inside that by a factor of 11, and the sampled PD loop loses under 1 % of its phase
    margin. Defaults: ``L / R`` = 0.4 ms gives 0.1 ms, twice the 50 us of a 1 kHz period's 20
    substeps, so the normal path takes its configured substeps unchanged.
    """
    n, j = config.gear_ratio, config.rotor_inertia_kg_m2
    fastest = max(
        resistance / config.inductance_H,
        kd / (n * j),
        2.0 * math.pi * config.bandwidth_hz,
    )
    return 0.25 / fastest


def initial_servo_state(channels: int = 3) -> np.ndarray:
    """The ``SERVO_STATE`` of servos at rest (no period run yet: ``T_er / T_ed`` reads 1)."""
    state = np.zeros(channels, SERVO_STATE)
    state["motor_efficiency"] = 1.0
    return state


@njit(cache=True)
def _motor_rates(
    i: float, omega: float, angle: float, volts: float, c: np.record
) -> tuple[float, float, float]:
    """The average-value motor (4)-(5) with the gearbox and line load: ``di/dt, dOmega/dt, dangle/dt``."""
    n = c.gear_ratio
    theta = angle / n
    load = c.load_stiffness * theta / n
    di = (volts - c.resistance * i - c.torque_constant * omega) / c.inductance
    domega = (c.torque_constant * i + c.field_torque - load - c.viscous_friction * omega) / c.rotor_inertia
    return di, domega, omega


@njit(cache=True)
def servo_period(c: np.record, state: np.record, theta_cmd: float, dt: float) -> float:
    """Advance one servo of channel ``c`` by a period of ``dt`` (any length); ``state`` in place.

    The period is split into ``c.substeps`` RK4 substeps, or more when that would make a substep
    longer than ``c.max_substep`` (a gap of several control periods): the stiff electrical mode
    then stays inside RK4's stability region whatever the period (:func:`max_substep`). Of a
    period longer than ``c.settle_span`` only its last ``settle_span`` seconds are run
    (:func:`settle_span`). A period that is not positive (or not a number) advances nothing.

    ``state.motor_efficiency`` receives the period's mean ``T_er`` over its mean ``T_ed`` (1 when
    the motor idled). Returns the output angle at the end of the period.
    """
    n = c.gear_ratio
    if not dt > 0.0:
        unchanged: float = state.motor_angle / n
        return unchanged
    substeps = c.substeps
    span = min(dt, c.settle_span)
    if span > substeps * c.max_substep:
        substeps = int(math.ceil(span / c.max_substep))
    h = span / substeps
    r0, kt = c.nominal_resistance, c.torque_constant
    feedforward = c.load_stiffness / n
    ted_sum = 0.0
    ter_sum = 0.0
    for _ in range(substeps):
        i, omega, angle = state.current, state.speed, state.motor_angle
        theta = angle / n
        u_f = math.floor(theta / c.pot_quantum + 0.5) * c.pot_quantum  # potentiometer
        ted = feedforward * theta_cmd + c.kp * (theta_cmd - u_f) - c.kd * omega / n
        volts = r0 * ted / kt + kt * omega
        volts = max(-c.supply, min(c.supply, volts))
        # RK4 on (i, Omega, angle) with V held over the substep
        a1, b1, c1 = _motor_rates(i, omega, angle, volts, c)
        a2, b2, c2 = _motor_rates(i + 0.5 * h * a1, omega + 0.5 * h * b1, angle + 0.5 * h * c1, volts, c)
        a3, b3, c3 = _motor_rates(i + 0.5 * h * a2, omega + 0.5 * h * b2, angle + 0.5 * h * c2, volts, c)
        a4, b4, c4 = _motor_rates(i + h * a3, omega + h * b3, angle + h * c3, volts, c)
        current: float = i + h / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
        speed: float = omega + h / 6.0 * (b1 + 2 * b2 + 2 * b3 + b4)
        motor_angle: float = angle + h / 6.0 * (c1 + 2 * c2 + 2 * c3 + c4)
        # travel stops: the output cannot pass its end stops
        limit = c.travel * n
        if motor_angle > limit:
            motor_angle = limit
            speed = min(speed, 0.0)
        elif motor_angle < -limit:
            motor_angle = -limit
            speed = max(speed, 0.0)
        state.current, state.speed, state.motor_angle = current, speed, motor_angle
        ted_sum += ted
        ter_sum += kt * current
    ted_mean = ted_sum / substeps
    ter_mean = ter_sum / substeps
    state.motor_efficiency = ter_mean / ted_mean if abs(ted_mean) > 1e-9 else 1.0
    output_angle: float = state.motor_angle / n
    return output_angle


@njit(cache=True)
def servo_delivery(
    channels: RecordArray, states: RecordArray, torque: FloatArray, dt: float, out: FloatArray
) -> None:
    """What the servos of ``channels`` put on the parafoil for the commanded ``torque`` over one
    period, into ``out``: ``theta_d = tau / K_s`` clipped to the travel, the servo's own loop and
    motor, ``K_s theta`` (an ideal channel passes the torque unchanged)."""
    for axis in range(channels.shape[0]):
        c, state = channels[axis], states[axis]
        k_s = c.effectiveness
        if c.ideal:
            state.command = torque[axis] / k_s
            state.angle = state.command
            out[axis] = torque[axis]
            continue
        wanted = torque[axis] / k_s
        # a command that is not a number holds the last one (a real servo keeps its set point)
        theta_cmd = max(-c.travel, min(c.travel, wanted)) if math.isfinite(wanted) else state.command
        state.command = theta_cmd
        state.angle = servo_period(c, state, theta_cmd, dt)
        out[axis] = k_s * state.angle


@njit(cache=True)
def servo_hold(channels: RecordArray, states: RecordArray, dt: float) -> None:
    """Advance the servos of ``channels`` by ``dt`` on the commands they hold (``state.command``):
    what they do between two commands when commands stop coming for a while."""
    for axis in range(channels.shape[0]):
        c, state = channels[axis], states[axis]
        if not c.ideal:
            state.angle = servo_period(c, state, state.command, dt)


@njit(cache=True)
def actuator_period(
    channels: RecordArray,
    states: RecordArray,
    segments: RecordArray,
    axes_mask: FloatArray,
    line: RecordArray,
    buffer: FloatArray,
    physical: bool,
    t: float,
    dt: float,
    periods: int,
    command: FloatArray,
    servo_torque: FloatArray,
    delivered: FloatArray,
    efficiency: FloatArray,
    bias: FloatArray,
    angle: FloatArray,
) -> None:
    """One command through the whole actuator block, as the servo bridge runs it, each output into
    its array: what :class:`ServoActuator` (or a :class:`hil.core.faults.FaultyActuator` alone)
    does in :meth:`~ServoActuator.deliver`, with the gap before it and what the bridge reports.

    - the servos of ``channels`` (none: the ideal actuator, ``servo_torque = command``, angles 0):
      a gap of ``periods > 1`` command periods first lets ``(periods - 1) dt`` pass on the commands
      held (:func:`servo_hold`), then one period ``dt`` on ``command`` (:func:`servo_delivery`);
      ``angle`` gets the output angles;
    - the fault model (6) behind the actuation delay (:func:`hil.core.faults.faulty_delivery`, the
      delay line ``line[0]`` with ``buffer``): ``delivered = eta(t) tau_servo + T'_e(t)``, with
      ``eta`` and ``T'_e`` of the schedule ``segments`` on ``axes_mask`` into ``efficiency`` and
      ``bias`` (:func:`hil.core.faults.fault_at`);
    - ``physical`` (``fault_source = "physical"``): no schedule and no delay, ``delivered`` is the
      servo torque, ``efficiency`` the measured ``T_er / T_ed`` (7) of the period, ``bias`` 0.
    """
    servos = channels.shape[0]
    if servos:
        if periods > 1:
            servo_hold(channels, states, (periods - 1) * dt)
        servo_delivery(channels, states, command, dt, servo_torque)
        for axis in range(servos):
            angle[axis] = states[axis].angle
    else:
        for axis in range(3):
            servo_torque[axis] = command[axis]
            angle[axis] = 0.0
    if physical:
        for axis in range(servos):
            delivered[axis] = servo_torque[axis]
            efficiency[axis] = states[axis].motor_efficiency
            bias[axis] = 0.0
    else:
        faulty_delivery(segments, axes_mask, line[0], buffer, t, servo_torque, efficiency, bias, delivered)


class ServoBank:
    """Three servo channels (roll, pitch, yaw), each with its own config and state.

    ``deliver(torque, dt)`` returns the torque the servos actually put on the parafoil (before the
    scheduled fault), by the compiled :func:`servo_delivery` (the batch simulator's too).
    ``angles`` holds the output angles, ``motor_efficiency`` the measured ``T_er / T_ed`` of the
    last period (1 where the motor was idle).
    """

    def __init__(self, configs: tuple[ServoConfig, ServoConfig, ServoConfig]) -> None:
        self.configs = configs
        self.channels = np.concatenate([servo_channel(c) for c in configs])
        self.reset()

    def reset(self) -> None:
        self.states = initial_servo_state(len(self.configs))

    @property
    def angles(self) -> np.ndarray:
        return self.states["angle"]

    @property
    def commands(self) -> np.ndarray:
        return self.states["command"]

    @property
    def currents(self) -> np.ndarray:
        return self.states["current"]

    @property
    def motor_efficiency(self) -> np.ndarray:
        return self.states["motor_efficiency"]

    def deliver(self, torque: np.ndarray, dt: float) -> np.ndarray:
        out = np.zeros(3)
        servo_delivery(self.channels, self.states, np.asarray(torque, float), float(dt), out)
        return out

    def hold(self, dt: float) -> None:
        """Let ``dt`` pass with each servo on the command it holds (:func:`servo_hold`)."""
        servo_hold(self.channels, self.states, float(dt))


class ServoActuator:
    """The servos, then the fault model (6): the actuator block of a run with servo dynamics.

    Same interface as :class:`hil.core.faults.FaultyActuator` (``schedule``, ``reset``, ``deliver``):
    ``tau_c = eta(t) tau_servo + T'_e(t)``, with ``tau_servo`` what the servos put on the parafoil
    for the (delayed) command. With ``fault_source = "physical"`` the schedule is not applied: the
    faults come from the motors themselves.
    """

    def __init__(self, bank: ServoBank, faulty: FaultyActuator, dt: float) -> None:
        self.bank = bank
        self.faulty = faulty
        self.schedule = faulty.schedule
        self.dt = dt
        self.physical = any(c.fault_source == "physical" for c in bank.configs)
        self.last_servo_torque = np.zeros(3)

    def reset(self) -> None:
        self.bank.reset()
        self.faulty.reset()
        self.last_servo_torque = np.zeros(3)

    def deliver(self, t: float, commanded: np.ndarray) -> np.ndarray:
        servo = self.bank.deliver(np.asarray(commanded, float), self.dt)
        self.last_servo_torque = servo
        if self.physical:
            return servo
        return self.faulty.deliver(t, servo)


class ActuatorPeriod:
    """An actuator block (a :class:`ServoActuator`, or a :class:`hil.core.faults.FaultyActuator`
    alone) run one command period at a time by the compiled :func:`actuator_period`, its outputs
    written into the arrays given here (the servo bridge gives the rows of its DELIVERED payload,
    so nothing is allocated per command).

    The actuator's records are looked up on every call: its ``reset`` replaces them. The result is
    the same, bit for bit, as the block's own steps (``tests/test_bldc.py`` holds them equal):
    ``bank.hold`` over the gap, ``deliver``, ``schedule.at`` for ``eta`` and ``T'_e``, the angles.
    """

    def __init__(
        self,
        actuator: ServoActuator | FaultyActuator,
        servo_torque: FloatArray,
        delivered: FloatArray,
        efficiency: FloatArray,
        bias: FloatArray,
        angle: FloatArray,
    ) -> None:
        self.actuator = actuator
        self.outputs = (servo_torque, delivered, efficiency, bias, angle)
        self.no_servos = (np.zeros(0, SERVO_CHANNEL), initial_servo_state(0))

    def run(self, t: float, dt: float, periods: int, command: FloatArray) -> None:
        """The command ``command`` at ``t`` after ``periods`` periods of ``dt`` since the last one."""
        a = self.actuator
        if isinstance(a, ServoActuator):
            channels, states, faulty, physical = a.bank.channels, a.bank.states, a.faulty, a.physical
        else:
            (channels, states), faulty, physical = self.no_servos, a, False
        schedule = faulty.schedule
        actuator_period(
            channels, states, schedule.table, schedule.mask, faulty.line, faulty.buffer, physical,
            t, dt, periods, command, *self.outputs,
        )  # fmt: skip
