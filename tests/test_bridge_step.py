"""The servo bridge's per-command path against the actuator block's own steps, bit for bit.

- :class:`hil.core.bldc.ActuatorPeriod` (one compiled call per command) gives what the block's
  steps give (``bank.hold`` over a gap, ``deliver``, ``schedule.at``, the angles), for every kind
  of actuator the bridge runs locally: BLDC servos with the schedule's faults, BLDC with physical
  faults, ideal servos, and the fault model alone with an actuation delay; across gaps, saturating
  commands, fault onsets and a reset;
- a real bridge (its options as ``hil bridge`` parses them, its UDP endpoint on 127.0.0.1) sends,
  for commands new, duplicate, reordered, clipped and after a gap, exactly those DELIVERED values,
  logs them in its rows, and counts its clips as ``np.clip`` would.
"""

from __future__ import annotations

import socket
from dataclasses import replace

import numpy as np
import pytest

from hil.config.scenario import build_actuator, load_scenario
from hil.core.bldc import ActuatorPeriod, ServoActuator, ServoConfig

H = 1e-3
# gaps of 1 to 700 steps, across the faults' onsets at 0.3 s and 1 s of iv_b2_fault_c
STEPS = [0, 1, 2, 3, 5, 6, 7, 40, 41, 42, 299, 300, 301, 302, 650, 651, 999, 1000, 1001, 1700, 1701, 1702]


def actuator(kind: str):
    scenario = load_scenario("demo_realtime")
    if kind == "faults_only":  # no servos, a delay of two steps
        s = load_scenario("iv_b2_fault_c")
        return build_actuator(replace(s, scenario=replace(s.scenario, actuation_delay_steps=2)), None)
    servo = {
        "bldc": scenario.servo,
        "ideal": replace(ServoConfig(), dynamics="ideal"),
        "physical": replace(
            ServoConfig(), fault_source="physical", winding_temperature_C=150.0, field_torque_Nm=0.02
        ),
    }[kind]
    return build_actuator(scenario, servo)


def general_period(a, t: float, periods: int, command: np.ndarray) -> tuple[np.ndarray, ...]:
    """The actuator block's own steps for one command: what the bridge did before one call did it."""
    if isinstance(a, ServoActuator):
        a.dt = H
        if periods > 1:
            a.bank.hold((periods - 1) * H)
    delivered = a.deliver(t, command)
    efficiency, bias = a.schedule.at(t)
    if isinstance(a, ServoActuator):
        servo, angles = a.last_servo_torque, a.bank.angles.copy()
        if a.physical:
            efficiency, bias = a.bank.motor_efficiency.copy(), np.zeros(3)
    else:
        servo, angles = command, np.zeros(3)
    return servo, delivered, efficiency, bias, angles


@pytest.mark.parametrize("kind", ["bldc", "physical", "ideal", "faults_only"])
def test_one_call_per_command_equals_the_blocks_own_steps_bit_for_bit(kind):
    reference, fast = actuator(kind), actuator(kind)
    outputs = tuple(np.zeros(3) for _ in range(5))
    period = ActuatorPeriod(fast, *outputs)
    rng = np.random.default_rng(7)
    steps = STEPS + [s + 2000 for s in STEPS]  # the second run after a reset
    last = -1
    for k, step in enumerate(steps):
        if k == len(STEPS):
            reference.reset()
            fast.reset()
            last = -1
        periods = 1 if last < 0 else step - last
        command = rng.uniform(-6e5, 6e5, 3)  # beyond the servos' 4e5 N m of travel too
        t = step * H
        expected = general_period(reference, t, periods, command)
        period.run(t, H, periods, command)
        for name, want, got in zip(
            ("servo", "delivered", "efficiency", "bias", "angle"), expected, outputs, strict=True
        ):
            assert np.array_equal(want, got), (kind, step, name, want, got)
        last = step
    # the run moved: the comparison is not between two idle blocks
    assert np.abs(outputs[1]).max() > 1e3
    if kind != "faults_only":
        assert np.abs(outputs[4]).max() > 0.05


@pytest.fixture
def bridge(tmp_path):
    """A bldc bridge with a 3e5 N m limit in this process, its DELIVERED to ``sink``."""
    from hil.realtime.node import Node
    from hil.realtime.options import Parser
    from servo_bridge.bridge import ServoBridge, add_arguments

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.settimeout(5.0)
    parser = Parser(prog="test-bridge")
    add_arguments(parser)
    args = parser.parse_args(
        ["--backend", "bldc", "--torque-limit-Nm", "3e5", "--bind", "127.0.0.1:0",
         "--plant", f"127.0.0.1:{sink.getsockname()[1]}", "--out", str(tmp_path)]
    )  # fmt: skip
    b = ServoBridge(args, Node("bridge", tmp_path))
    b.warm()
    yield b, sink
    b.endpoint.close()
    sink.close()


def test_the_bridge_sends_and_logs_what_the_blocks_own_steps_give(bridge):
    from hil.io.protocol import MessageType, decode, encode, payload

    b, sink = bridge
    reference = build_actuator(load_scenario("demo_realtime"), ServoConfig())
    zero = np.zeros(3)
    rng = np.random.default_rng(11)
    # (seq, step): new, a duplicate, one reordered, gaps, and torques beyond the 3e5 N m limit
    plan = [(1, 0), (2, 1), (3, 2), (4, 2), (6, 5), (5, 4), (7, 6), (8, 40), (9, 41), (10, 300), (11, 301)]
    torques = {step: rng.uniform(-4e5, 4e5, 3) for _, step in plan}
    torques[1] = np.array([1e4, -2e4, 3e4])  # inside the limit on every axis
    torques[6] = np.array([2.9e5, -3e5, 3e5])  # at the limit: not a clip
    answers, expected, clips, last = [], [], 0, -1
    for seq, step in plan:
        values = payload(MessageType.COMMAND, torque=torques[step], disturbance_estimate=zero,
                         reference=zero, reference_rate=zero, bound=-np.ones(3))  # fmt: skip
        b.handle(encode(MessageType.COMMAND, seq, step, step * 1_000_000, values=values), ("127.0.0.1", 9))
        queue, b.queue = b.queue, []
        for message, stamps in queue:
            b.process(message, stamps)
        if step < last:  # reordered: dropped, no answer
            continue
        answers.append(decode(sink.recv(4096), {MessageType.DELIVERED}))
        if step == last:  # a duplicate: the last answer again, the servos not moved
            expected.append(expected[-1])
            continue
        command = np.clip(torques[step], -3e5, 3e5)
        clips += not np.array_equal(command, torques[step])
        outputs = general_period(reference, step * H, 1 if last < 0 else step - last, command)
        expected.append((command, *(np.array(x) for x in outputs)))
        last = step
    names = ("servo_torque", "delivered", "efficiency", "bias", "servo_angle")
    for message, want in zip(answers, expected, strict=True):
        for name, value in zip(names, want[1:], strict=True):
            assert np.array_equal(message.field(name), value), (message.step, name)
    assert [m.step for m in answers] == [0, 1, 2, 2, 5, 6, 40, 41, 300, 301]
    assert b.clipped == clips > 0
    assert b.link.discarded["duplicate"] == 1
    rows = b.records.read()
    used = [
        w for m, w in zip(answers, expected, strict=True) if m is not answers[3]
    ]  # the duplicate is no row
    assert rows["step"].tolist() == [0, 1, 2, 5, 6, 40, 41, 300, 301]
    for column, index in (("commanded", 0), ("servo", 1), ("delivered", 2), ("efficiency", 3),
                          ("bias", 4), ("angle", 5)):  # fmt: skip
        assert np.array_equal(rows[column], np.array([w[index] for w in used])), column
