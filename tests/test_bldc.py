"""BLDC servo emulator (paper (4)-(7), Fig. 2): torque constant, loop bandwidth, thermal eta,
external field, and exact scheduled faults with ideal dynamics."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.config.scenario import build_actuator, load_scenario
from hil.core.bldc import ServoActuator, ServoBank, ServoConfig, servo_channel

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


# --- soundness for any period and any command ---------------------------------------------------

DEFAULT = ServoConfig()
LIMIT = DEFAULT.travel_rad * DEFAULT.effectiveness_Nm_per_rad


def _assert_sound(servos: ServoBank, out: np.ndarray) -> None:
    s = servos.states
    for name in ("current", "speed", "motor_angle", "angle", "command", "motor_efficiency"):
        assert np.isfinite(s[name]).all(), (name, s)
    assert np.abs(servos.angles).max() <= DEFAULT.travel_rad
    assert np.abs(out).max() <= LIMIT
    # the supply bounds the current: |i| <= (V + k_e |Omega|) / R, and the motor never spins past its
    # no-load speed V / k_e, so |i| <= 2 V / R (reached when the driver reverses a motor at full speed;
    # hypothesis found 1.0100005 V / R after a gap, with the motor still turning against the supply)
    assert np.abs(s["current"]).max() <= 2 * DEFAULT.supply_V / DEFAULT.resistance_ohm


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(1, 1000),
            st.lists(st.floats(-1e8, 1e8, allow_nan=False), min_size=3, max_size=3),
        ),
        min_size=1,
        max_size=6,
    )
)
def test_any_gap_and_any_command_keep_the_servo_finite_within_travel_and_settling(sequence):
    """Random gaps of 1 to 1000 steps and commands up to +-1e8 N m (the bridge's sanity cap): the
    state stays finite, the output within its travel (the delivered torque within K_s times it),
    and a gap long enough to settle in (100 ms: the 40 Hz loop settles in ~4 ms, a slew across the
    travel takes ~20 ms) ends at the commanded angle, on the commanded side: no snap to the
    opposite stop (the old fixed 20 substeps went unstable from a gap of 30 steps on)."""
    servos = bank(DEFAULT)
    run(servos, [0.0, 0.0, 0.0], 5)
    for gap, command in sequence:
        out = servos.deliver(np.asarray(command), gap * 0.001)
        _assert_sound(servos, out)
        target = np.clip(np.asarray(command) / DEFAULT.effectiveness_Nm_per_rad, -1.0, 1.0)
        if gap >= 100:
            assert np.abs(servos.angles - target).max() < 0.01, (gap, command, servos.angles)


def test_a_saturated_command_after_a_gap_stays_on_its_side():
    """Finding: after a command gap of 49 steps with a saturated command, the servo snapped to the
    opposite stop (-4e5 N m for +1e8) and went NaN later. Now every gap keeps it at its stop."""
    for gap in (2, 30, 49, 60, 200, 1000, 20_000):
        servos = bank(DEFAULT)
        run(servos, [1e8, -1e8, 1e8], 100)
        for _ in range(3):
            out = servos.deliver(np.array([1e8, -1e8, 1e8]), gap * 0.001)
            _assert_sound(servos, out)
            assert out[0] > 0.99 * LIMIT and out[1] < -0.99 * LIMIT and out[2] > 0.99 * LIMIT, (gap, out)


def test_a_non_finite_command_holds_the_last_and_a_bad_period_advances_nothing():
    servos = bank(DEFAULT)
    run(servos, [1e5, 0.0, -1e5], 100)
    held = servos.commands.copy()
    out = servos.deliver(np.array([np.nan, np.inf, -np.inf]), 0.001)
    _assert_sound(servos, out)
    assert np.array_equal(servos.commands, [held[0], 0.0, held[2]])
    before = servos.states.copy()
    for dt in (0.0, -1.0, np.nan):
        servos.deliver(np.array([1e5, 0.0, -1e5]), dt)
        assert np.array_equal(
            servos.states[["current", "speed", "motor_angle"]], before[["current", "speed", "motor_angle"]]
        )


def test_a_one_kilohertz_period_takes_the_configured_substeps_unchanged():
    """The normal path is the old one, bit for bit: with the substep cap lifted the results are
    identical, so the cap only acts on longer periods (lockstep stays equal to the simulator)."""
    capped, free = bank(DEFAULT), bank(DEFAULT)
    free.channels["max_substep"] = np.inf
    rng = np.random.default_rng(5)
    for _ in range(300):
        command = rng.normal(0.0, 3e5, 3)
        assert np.array_equal(capped.deliver(command, 0.001), free.deliver(command, 0.001))
    assert DEFAULT.substeps * servo_channel(DEFAULT)["max_substep"][0] > 0.001  # the cap is not hit


def test_a_gap_is_integrated_on_the_held_command():
    """``hold`` runs the servos on the commands they hold; a later command then moves them from
    there, as after the same time of single periods."""
    a, b = bank(DEFAULT), bank(DEFAULT)
    run(a, [2e5, 0.0, 0.0], 10)
    run(b, [2e5, 0.0, 0.0], 10)
    a.hold(0.05)
    run(b, [2e5, 0.0, 0.0], 50)
    np.testing.assert_allclose(a.angles, b.angles, atol=1e-3)
    assert abs(a.angles[0] - 0.5) < 0.01  # settled at 2e5 / 4e5


@pytest.mark.bench
def test_a_standalone_bridge_answers_finite_torques_across_gaps_over_udp(tmp_path):
    """Finding 1 as an outside tester met it: COMMANDs packed by hand to a standalone ``hil bridge``
    (BLDC backend) with a saturated torque and gaps of 49 to 1000 steps. Every DELIVERED is finite,
    and on the commanded side (roll +1e8, pitch -1e8). The old bridge answered -4e5 N m for +1e8
    after the first 49-step gap."""
    import os
    import socket
    import subprocess
    import sys

    from hil.io.protocol import ControlCode, MessageType, decode, encode, payload

    plant = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    plant.bind(("127.0.0.1", 0))
    plant.settimeout(5.0)
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    proc = subprocess.Popen(
        [sys.executable, "-m", "servo_bridge.bridge", "--backend", "bldc", "--bind", "127.0.0.1:0",
         "--plant", f"127.0.0.1:{plant.getsockname()[1]}", "--out", str(tmp_path), "--exit-after-s", "20"],
        stdout=subprocess.PIPE, env=env, text=True,
    )  # fmt: skip
    try:
        line = proc.stdout.readline() if proc.stdout else ""
        assert line.startswith("READY bridge"), line
        host, port = line.split()[2].split(":")
        bridge = (host, int(port))
        steps = list(range(100)) + [149, 150, 400, 401, 1401, 1402, 2402]
        torque = [1e8, -1e8, 0.0]
        zero = np.zeros(3)
        values = payload(
            MessageType.COMMAND,
            torque=torque,
            disturbance_estimate=zero,
            reference=zero,
            reference_rate=zero,
            bound=-np.ones(3),
        )
        answers = []
        for seq, step in enumerate(steps, start=1):
            plant.sendto(encode(MessageType.COMMAND, seq, step, int(step * 1e6), values=values), bridge)
            answers.append(decode(plant.recv(4096), {MessageType.DELIVERED}))
        stop = encode(MessageType.CONTROL, len(steps) + 1, 0, 0, code=ControlCode.STOP)
        plant.sendto(stop, bridge)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        plant.close()
    delivered = np.array([m.field("delivered") for m in answers])
    assert [m.step for m in answers] == steps
    assert np.isfinite(delivered).all()
    assert (delivered[50:, 0] > 0.99 * LIMIT).all() and (delivered[50:, 1] < -0.99 * LIMIT).all(), delivered[
        95:
    ]
