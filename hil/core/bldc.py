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
from pydantic import ConfigDict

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


# parameter vector layout for the compiled step
(P_R0, P_L, P_KT, P_J, P_B, P_V, P_N, P_KL, P_KP, P_KD, P_TRAVEL, P_QUANT) = range(12)


def pack(config: ServoConfig) -> np.ndarray:
    kp, kd = config.gains()
    quantum = 2.0 * config.travel_rad / (2**config.pot_bits)
    return np.array(
        [
            config.resistance_ohm,
            config.inductance_H,
            config.torque_constant_Nm_A,
            config.rotor_inertia_kg_m2,
            config.viscous_friction_Nm_s,
            config.supply_V,
            config.gear_ratio,
            config.load_stiffness_Nm_rad,
            kp,
            kd,
            config.travel_rad,
            quantum,
        ]
    )


@njit(cache=True)
def _motor_rates(i, omega, angle, volts, resistance, field, p):
    n = p[P_N]
    theta = angle / n
    load = p[P_KL] * theta / n
    di = (volts - resistance * i - p[P_KT] * omega) / p[P_L]
    domega = (p[P_KT] * i + field - load - p[P_B] * omega) / p[P_J]
    return di, domega, omega


@njit(cache=True)
def servo_period(state, theta_cmd, resistance, field, dt, substeps, p, log):
    """Advance one servo by one control period; ``state = [i, Omega, motor angle]`` in place.

    ``log`` receives ``[T_ed, T_er]`` averaged over the period (for the measured ``eta``).
    Returns the output angle at the end of the period.
    """
    h = dt / substeps
    n = p[P_N]
    r0, kt = p[P_R0], p[P_KT]
    feedforward = p[P_KL] / n
    ted_sum = 0.0
    ter_sum = 0.0
    for _ in range(substeps):
        i, omega, angle = state[0], state[1], state[2]
        theta = angle / n
        u_f = math.floor(theta / p[P_QUANT] + 0.5) * p[P_QUANT]  # potentiometer
        ted = feedforward * theta_cmd + p[P_KP] * (theta_cmd - u_f) - p[P_KD] * omega / n
        volts = r0 * ted / kt + kt * omega
        volts = max(-p[P_V], min(p[P_V], volts))
        # RK4 on (i, Omega, angle) with V held over the substep
        a1, b1, c1 = _motor_rates(i, omega, angle, volts, resistance, field, p)
        a2, b2, c2 = _motor_rates(
            i + 0.5 * h * a1, omega + 0.5 * h * b1, angle + 0.5 * h * c1, volts, resistance, field, p
        )
        a3, b3, c3 = _motor_rates(
            i + 0.5 * h * a2, omega + 0.5 * h * b2, angle + 0.5 * h * c2, volts, resistance, field, p
        )
        a4, b4, c4 = _motor_rates(i + h * a3, omega + h * b3, angle + h * c3, volts, resistance, field, p)
        state[0] = i + h / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
        state[1] = omega + h / 6.0 * (b1 + 2 * b2 + 2 * b3 + b4)
        state[2] = angle + h / 6.0 * (c1 + 2 * c2 + 2 * c3 + c4)
        # travel stops: the output cannot pass its end stops
        limit = p[P_TRAVEL] * n
        if state[2] > limit:
            state[2] = limit
            state[1] = min(state[1], 0.0)
        elif state[2] < -limit:
            state[2] = -limit
            state[1] = max(state[1], 0.0)
        ted_sum += ted
        ter_sum += kt * state[0]
    log[0] = ted_sum / substeps
    log[1] = ter_sum / substeps
    return state[2] / n


class ServoBank:
    """Three servo channels (roll, pitch, yaw), each with its own config and state.

    ``deliver(t, torque, dt)`` returns the torque the servos actually put on the parafoil (before the
    scheduled fault). ``angles`` holds the output angles, ``motor_efficiency`` the measured
    ``T_er / T_ed`` of the last period (1 where the motor was idle).
    """

    def __init__(self, configs: tuple[ServoConfig, ServoConfig, ServoConfig]) -> None:
        self.configs = configs
        self.params = [pack(c) for c in configs]
        self.reset()

    def reset(self) -> None:
        self.states = [np.zeros(3) for _ in self.configs]
        self.angles = np.zeros(3)
        self.commands = np.zeros(3)
        self.currents = np.zeros(3)
        self.motor_efficiency = np.ones(3)
        self._log = np.zeros(2)

    def deliver(self, torque: np.ndarray, dt: float) -> np.ndarray:
        out = np.zeros(3)
        for axis, config in enumerate(self.configs):
            k_s = config.effectiveness_Nm_per_rad
            if config.dynamics == "ideal":
                self.commands[axis] = torque[axis] / k_s
                self.angles[axis] = self.commands[axis]
                out[axis] = torque[axis]
                continue
            theta_cmd = max(-config.travel_rad, min(config.travel_rad, torque[axis] / k_s))
            self.commands[axis] = theta_cmd
            resistance, field = config.resistance_ohm, 0.0
            if config.fault_source == "physical":
                resistance = config.resistance_ohm / config.efficiency_from_temperature(
                    config.winding_temperature_C
                )
                field = config.field_torque_Nm
            theta = servo_period(
                self.states[axis],
                theta_cmd,
                resistance,
                field,
                dt,
                config.substeps,
                self.params[axis],
                self._log,
            )
            self.angles[axis] = theta
            self.currents[axis] = self.states[axis][0]
            ted, ter = self._log
            self.motor_efficiency[axis] = ter / ted if abs(ted) > 1e-9 else 1.0
            out[axis] = k_s * theta
        return out


class ServoActuator:
    """The servos, then the fault model (6): the actuator block of a run with servo dynamics.

    Same interface as :class:`hil.core.faults.FaultyActuator` (``schedule``, ``reset``, ``deliver``):
    ``tau_c = eta(t) tau_servo + T'_e(t)``, with ``tau_servo`` what the servos put on the parafoil
    for the (delayed) command. With ``fault_source = "physical"`` the schedule is not applied: the
    faults come from the motors themselves.
    """

    def __init__(self, bank: ServoBank, faulty, dt: float) -> None:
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
