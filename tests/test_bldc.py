"""BLDC servo emulator (paper (4)-(7), Fig. 2): torque constant, loop bandwidth, thermal eta,
external field, and exact scheduled faults with ideal dynamics."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from hil.config.scenario import build_actuator, load_scenario
from hil.core.bldc import ServoActuator, ServoBank, ServoConfig

FINE = ServoConfig(pot_bits=24)  # no visible potentiometer quantisation


def bank(config: ServoConfig) -> ServoBank:
    return ServoBank((config, config, config))


def run(servos: ServoBank, torque, steps: int, dt: float = 0.001) -> np.ndarray:
    out = np.zeros((steps, 3))
    for k in range(steps):
        out[k] = servos.deliver(np.asarray(torque, float), dt)
    return out


def test_steady_torque_follows_the_torque_constant():
    """At rest the motor torque k_t i balances the line load k_L theta / N, for every command."""
    loads, currents = [], []
    for command in (2e4, 8e4, 2e5, -1.5e5):
        servos = bank(FINE)
        run(servos, [0.0, 0.0, command], 300)
        theta, current = servos.angles[2], servos.currents[2]
        loads.append(FINE.load_stiffness_Nm_rad * theta / FINE.gear_ratio)
        currents.append(current)
    slope = np.polyfit(currents, loads, 1)[0]
    assert slope == pytest.approx(FINE.torque_constant_Nm_A, rel=1e-3)


def test_position_loop_step_matches_its_stated_bandwidth():
    """A small step (no voltage saturation) follows the second-order loop the gains were designed
    for: ``w_n = 2 pi f_bw``, damping ``zeta``. The electrical lag L/R = 0.4 ms is the only
    difference; the RMS deviation is under 2 % of the step."""
    servos = bank(FINE)
    step_rad = 0.02
    torque = step_rad * FINE.effectiveness_Nm_per_rad
    dt, steps = 0.001, 150
    response = run(servos, [0.0, 0.0, torque], steps)[:, 2] / FINE.effectiveness_Nm_per_rad
    w, z = 2 * math.pi * FINE.bandwidth_hz, FINE.damping_ratio
    t = (np.arange(steps) + 1) * dt
    wd = w * math.sqrt(1 - z * z)
    ideal = step_rad * (1 - np.exp(-z * w * t) * (np.cos(wd * t) + z * w / wd * np.sin(wd * t)))
    assert np.sqrt(np.mean((response - ideal) ** 2)) < 0.02 * step_rad
    # and the -3 dB bandwidth claim is not vacuous: a loop twice as fast differs clearly
    fast = bank(replace(FINE, bandwidth_hz=2 * FINE.bandwidth_hz))
    fast_response = run(fast, [0.0, 0.0, torque], steps)[:, 2] / FINE.effectiveness_Nm_per_rad
    assert np.sqrt(np.mean((fast_response - ideal) ** 2)) > 0.05 * step_rad


@pytest.mark.parametrize("temperature", [25.0, 80.0, 150.0])
def test_winding_temperature_gives_the_expected_eta(temperature):
    """Voltage-mode driver calibrated at R0: ``eta = T_er / T_ed = R0 / R(T)``, paper (7)."""
    config = replace(FINE, fault_source="physical", winding_temperature_C=temperature)
    servos = bank(config)
    run(servos, [0.0, 0.0, 1e5], 300)
    expected = 1.0 / (1.0 + 0.00393 * (temperature - 25.0))
    assert servos.motor_efficiency[2] == pytest.approx(expected, rel=1e-3)


def test_external_field_gives_a_bias_torque():
    """A rotor torque T_f from an external field shifts the output by ``N T_f / (k_L + N Kp)``:
    a bias of ``K_s`` times that on the parafoil, present with a zero command."""
    field = 0.05
    config = replace(FINE, fault_source="physical", field_torque_Nm=field)
    servos = bank(config)
    delivered = run(servos, [0.0, 0.0, 0.0], 300)[-1, 2]
    kp, _ = config.gains()
    n = config.gear_ratio
    expected = config.effectiveness_Nm_per_rad * n * field / (config.load_stiffness_Nm_rad + n * kp)
    assert delivered == pytest.approx(expected, rel=0.01)
    assert abs(delivered) > 100.0


@pytest.mark.parametrize("fault", ["a", "b", "c", "d"])
def test_scheduled_faults_are_exact_with_ideal_dynamics(fault):
    """(58)-(61): with ideal servo dynamics the bridge's actuator gives exactly eta tau + T'_e."""
    scenario = load_scenario(f"iv_b2_fault_{fault}")
    actuator = build_actuator(scenario, ServoConfig(dynamics="ideal"))
    assert isinstance(actuator, ServoActuator)
    rng = np.random.default_rng(3)
    for k in range(0, 6000, 7):
        t = k * 0.001
        command = rng.normal(0.0, 5e4, 3)
        eta, bias = actuator.schedule.at(t)
        assert np.array_equal(actuator.deliver(t, command), eta * command + bias)


def test_servo_travel_limits_the_delivered_torque():
    servos = bank(FINE)
    out = run(servos, [0.0, 0.0, 1e7], 300)
    limit = FINE.travel_rad * FINE.effectiveness_Nm_per_rad
    assert out[:, 2].max() <= limit + 1e-6
    assert out[-1, 2] == pytest.approx(limit, rel=1e-6)
