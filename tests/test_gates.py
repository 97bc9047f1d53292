"""Plausibility gates (docs/integrity.md): nothing absurd reaches the dynamics, a servo or the SMDO.

In process: the pure gates of hil.core.plausibility, the SMDO's restart (compiled and Python). Over
real UDP: a standalone plant and a standalone controller, the test playing their peers with
datagrams packed by hand (hil.io.protocol), so that each forged value arrives at a known step."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from host_load import EXIT_S
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.config.scenario import build_control, build_reference, load_scenario
from hil.core.observer import ObserverGains, SlidingModeDisturbanceObserver
from hil.core.plants.base import Measurement
from hil.core.plausibility import (
    ENVELOPE,
    EventThrottle,
    MeasurementGate,
    MeasurementLimits,
    delivered_torque_limit,
    state_violation,
    torque_violation,
)
from hil.io.protocol import INDEX, ControlCode, MessageType, decode, encode, payload
from hil.realtime.health import EXIT_LOOP_FAILED, EXIT_OK
from hil.sim.simulator import simulate

ROOT = Path(__file__).resolve().parents[1]
ABSURD = [1e300, -1e300, np.inf, -np.inf, np.nan, 1e9, -1e9, 60.0, 1e-300]


# --- the pure gates ----------------------------------------------------------------------------


def test_the_event_throttle_counts_all_and_records_one_per_second():
    throttle = EventThrottle(1.0)
    recorded = [throttle.record(k * 0.001) for k in range(5000)]  # 5 s of one rejection per step
    assert throttle.count == 5000 and sum(recorded) == 5 == throttle.recorded
    assert recorded[0] and recorded[1000] and not recorded[999]
    assert throttle.record(0.0)  # a plant reset (time back to 0) is recorded again


def test_state_and_torque_violations():
    zero = np.zeros(3)
    assert state_violation(zero, zero, zero, ENVELOPE) is None
    assert state_violation(np.array([0, 0, np.nan]), zero, None, ENVELOPE) == "state_nonfinite"
    assert state_violation(zero, zero, np.array([np.inf, 0, 0]), ENVELOPE) == "state_nonfinite"
    assert state_violation(np.array([0, 0, 101.0]), zero, None, ENVELOPE) == "state_out_of_envelope"
    assert state_violation(zero, np.array([0, -51.0, 0]), None, ENVELOPE) == "state_out_of_envelope"
    assert state_violation(zero, zero, np.array([300.0, 200.0, 0]), ENVELOPE) == "state_out_of_envelope"
    limit = delivered_torque_limit(1e8, 5e4)
    assert limit == pytest.approx(1.1 * (1e8 + 5e4))
    assert torque_violation([1e8, -1e8, 5e4], limit) is None
    assert torque_violation([0, 1e300, 0], limit) == "beyond_limit"
    assert torque_violation([0, np.nan, 0], limit) == "nonfinite"


def _gate(name: str) -> MeasurementGate:
    from controller_client.client import ControllerGates

    return ControllerGates(load_scenario(name)).measurement


@pytest.mark.parametrize(
    "name, controllers",
    [
        ("demo_realtime", ["fpbsmc"]),  # BLDC servos: the tightest acceleration bound
        ("iv_b2_fault_d", ["fpbsmc", "smc", "bsmc", "pbc"]),
        ("iv_b2_nine_dof_fault_c", ["fpbsmc", "bsmc"]),
    ],
)
def test_the_measurement_gate_accepts_every_step_of_real_runs(name, controllers):
    """No false alarm: every measurement of in-process runs of the paper's scenarios passes, and the
    largest step-to-step rate change stays far inside the bound (the margin is reported)."""
    scenario = load_scenario(name).with_duration(4.0)
    h = scenario.scenario.step_s
    for controller in controllers:
        result = simulate(scenario, controller, True)
        gate = _gate(name)
        reasons = [
            gate.check(k * h, a, w) for k, (a, w) in enumerate(zip(result.attitude, result.rate, strict=True))
        ]
        assert reasons == [None] * len(reasons), (controller, next(r for r in reasons if r))
        largest = np.abs(np.diff(result.rate, axis=0)).max() / h
        assert largest < gate.limits.acceleration_rad_s2 / 5, (controller, largest)


def test_the_measurement_gate_rejects_absurd_values_and_impossible_jumps_then_heals():
    limits = MeasurementLimits(ENVELOPE, acceleration_rad_s2=100.0)
    gate = MeasurementGate(limits)
    att, rate, h = np.array([0.0, 0.0, 0.1]), np.array([0.0, 0.0, 0.2]), 0.001
    assert gate.check(0.0, att, rate) is None
    assert gate.check(h, att + rate * h, rate + 0.05) is None  # 50 rad/s^2: possible
    cases = {
        "nonfinite": (att, np.array([0, 0, np.nan])),
        "attitude_bound": (np.array([0, 0, 1e300]), rate),
        "rate_bound": (att, np.array([0, 1e300, 0])),
        "rate_jump": (att, rate + 1.0),  # 1 rad/s in 1 ms: 1000 rad/s^2
        "attitude_jump": (att + 0.01, rate),  # 10 rad/s of motion at a rate of 0.25
    }
    for reason, (a, w) in cases.items():
        assert gate.check(2 * h, a, w) == reason
    # the reference stayed the last accepted measurement; a real body that moved while rejected is
    # accepted again once its motion is possible in the time since (1 rad/s after 20 ms: 50 rad/s^2)
    assert gate.check(0.021, att + 0.005, rate + 1.0) is None


# --- the SMDO never goes non-finite ------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(st.sampled_from(ABSURD), st.integers(0, 2), st.integers(1, 400)), min_size=1, max_size=8
    )
)
def test_the_smdo_state_stays_finite_whatever_the_rates_and_torques(sequence):
    """Compiled and Python SMDO fed absurd (finite) rates and torques: the state and D_hat stay
    finite; a step that would have made them non-finite restarts the observer and is counted."""
    scenario = load_scenario("iv_b2_fault_c")
    compiled = build_control(scenario, "fpbsmc", True)
    observer = SlidingModeDisturbanceObserver(ObserverGains(), scenario.plant_inertia())
    reference = build_reference(scenario)
    rng = np.random.default_rng(len(sequence))
    t = 0.0
    for value, axis, gap in sequence:
        rate = rng.normal(0.0, 0.1, 3)
        if np.isfinite(value):
            rate[axis] = value
        torque = np.array([0.0, 0.0, value if np.isfinite(value) else 0.0])
        dt = gap * 0.001
        t += dt
        out = compiled.step(t, Measurement(np.zeros(3), rate), reference.sample(t), dt)
        state = compiled.state[0]
        for name in ("delta", "s1", "observer_error", "previous_torque"):
            assert np.isfinite(state[name]).all(), name
        assert np.isfinite(out.disturbance_estimate).all() and np.isfinite(out.torque).all()
        observer.update(rate, torque, dt)
        assert np.isfinite(observer.estimate).all() and np.isfinite(observer.s1).all()
        assert observer.delta is not None and np.isfinite(observer.delta).all()


def test_an_absurd_rate_restarts_the_smdo_and_it_recovers():
    scenario = load_scenario("iv_b2_fault_c")
    observer = SlidingModeDisturbanceObserver(ObserverGains(), scenario.plant_inertia())
    for _ in range(5):
        observer.update(np.zeros(3), np.zeros(3), 0.001)
    observer.update(np.array([0.0, 0.0, 1e300]), np.zeros(3), 0.001)  # delta takes 1e300
    observer.update(np.zeros(3), np.zeros(3), 0.001)  # e ~ 1e300: sig^(13/9) overflows
    assert observer.resets >= 1 and np.isfinite(observer.estimate).all()


# --- real processes over UDP --------------------------------------------------------------------


def _spawn(module: str, args: list[str]) -> tuple[subprocess.Popen, tuple[str, int]]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, "-m", module, "--bind", "127.0.0.1:0", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
        text=True,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line.startswith("READY"):
        proc.kill()
        raise AssertionError(f"{module} did not start: {line!r} {proc.communicate()[1][-2000:]}")
    host, port = line.split()[2].split(":")
    return proc, (host, int(port))


def _socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(5.0)
    return s


def _finish(proc: subprocess.Popen) -> int:
    try:
        return proc.wait(timeout=EXIT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _delivered(torque) -> np.ndarray:
    zero = np.zeros(3)
    return payload(
        MessageType.DELIVERED,
        delivered=torque,
        servo_torque=zero,
        efficiency=np.ones(3),
        bias=zero,
        servo_angle=zero,
    )


def _play_bridge(peer: socket.socket, plant, torques: dict[int, list[float]], steps: int) -> list:
    """Answer each STATE the lockstep plant sends with a DELIVERED for its step (``torques``: the
    forged ones by step, zero otherwise); return the states, stop at the plant's STOP."""
    states, seq = [], 0
    while True:
        message = decode(peer.recv(4096))
        if message.kind == MessageType.CONTROL:
            assert message.code == ControlCode.STOP
            return states
        if message.kind != MessageType.STATE or (states and message.step == states[-1].step):
            continue  # a resent state: answered already
        states.append(message)
        seq += 1
        torque = torques.get(message.step, [0.0, 0.0, 0.0])
        peer.sendto(
            encode(MessageType.DELIVERED, seq, message.step, message.sim_time_ns, values=_delivered(torque)),
            plant,
        )
        assert len(states) <= steps


PLANT_ARGS = ["--scenario", "iv_b2_fault_c", "--mode", "lockstep", "--autostart", "--resend-s", "2"]


@pytest.mark.bench
def test_a_delivered_torque_of_1e300_is_refused_by_the_running_plant(tmp_path):
    """Finding: a DELIVERED with a valid CRC and 1e300 N m was applied; the state went NaN, exit 0.
    Now: refused and counted, the failsafe applied for its step, the state finite to the end, the
    event recorded once per simulated second (60 forged torques in 0.5 s: one event), exit 0."""
    peer = _socket()
    me = f"127.0.0.1:{peer.getsockname()[1]}"
    proc, plant = _spawn(
        "plant_server.server",
        [*PLANT_ARGS, "--duration", "0.5", "--controller", me, "--notify", me, "--out", str(tmp_path)],
    )
    try:
        forged = {k: [0.0, 0.0, 1e300] for k in range(200, 260)}
        forged[300] = [0.0, -1e300, 0.0]
        forged.update({k: [0.0, 0.0, 1e5] for k in range(150, 200)})  # real torques: the failsafe holds them
        states = _play_bridge(peer, plant, forged, 500)
    finally:
        peer.close()
    assert _finish(proc) == EXIT_OK
    report = json.loads((tmp_path / "plant.json").read_text())
    arrays = np.load(tmp_path / "plant.npz")
    assert len(states) == 500 and report["steps"] == 500
    assert report["torque_rejected"] == 61
    assert np.isfinite(arrays["truth"]).all() and np.abs(arrays["applied"]).max() == 1e5
    assert arrays["failsafe"][200:260].all() and arrays["failsafe"][300] and arrays["failsafe"].sum() == 61
    assert np.array_equal(arrays["applied"][200:260], np.tile([0.0, 0.0, 1e5], (60, 1)))  # hold
    assert report["failsafe_s"] == pytest.approx(0.061) and report["failsafe_longest_s"] == pytest.approx(
        0.06
    )
    events = [e for e in report["events"] if e["kind"] == "torque_rejected"]
    assert len(events) == 1 and events[0]["step"] == 200 and events[0]["reason"] == "beyond_limit"


@pytest.mark.bench
def test_a_long_failsafe_stretch_records_failsafe_limit_once(tmp_path):
    peer = _socket()
    me = f"127.0.0.1:{peer.getsockname()[1]}"
    proc, plant = _spawn(
        "plant_server.server",
        [*PLANT_ARGS, "--duration", "0.4", "--failsafe-limit-ms", "50", "--controller", me, "--notify", me,
         "--out", str(tmp_path)],
    )  # fmt: skip
    try:
        forged = {k: [1e300, 0.0, 0.0] for k in [*range(100, 151), *range(200, 300)]}  # 51 ms, 100 ms
        _play_bridge(peer, plant, forged, 400)
    finally:
        peer.close()
    # the run goes on to its end; the failed event makes the plant exit 3 (Node.run_guarded)
    assert _finish(proc) == EXIT_LOOP_FAILED
    report = json.loads((tmp_path / "plant.json").read_text())
    events = [e for e in report["events"] if e["kind"] == "failsafe_limit"]
    assert len(events) == 1 and events[0]["step"] == 150
    assert report["failsafe_over_limit"] == 2 and report["failsafe_longest_s"] == pytest.approx(0.1)


@pytest.mark.bench
def test_a_state_out_of_its_envelope_stops_the_plant_with_exit_3(tmp_path):
    """1e8 N m (within the torque limit) held on the second-order plant spins it past 50 rad/s in a
    few steps: state_out_of_envelope, the peers told to stop, the report and arrays written, exit 3."""
    peer = _socket()
    me = f"127.0.0.1:{peer.getsockname()[1]}"
    proc, plant = _spawn(
        "plant_server.server",
        [*PLANT_ARGS, "--duration", "1.0", "--plant-model", "second_order", "--controller", me,
         "--notify", me, "--out", str(tmp_path)],
    )  # fmt: skip
    try:
        states = _play_bridge(peer, plant, {k: [0.0, 0.0, 1e8] for k in range(1000)}, 1000)
    finally:
        peer.close()
    assert _finish(proc) == EXIT_LOOP_FAILED
    report = json.loads((tmp_path / "plant.json").read_text())
    assert report["state_failure"] == "state_out_of_envelope" and report["steps"] == len(states) < 100
    assert [e["kind"] for e in report["events"]].count("state_out_of_envelope") == 1
    arrays = np.load(tmp_path / "plant.npz")
    assert len(arrays["step"]) == report["steps"] and np.isfinite(arrays["truth"]).all()


def _state_values(attitude, rate) -> np.ndarray:
    zero = np.zeros(3)
    return payload(
        MessageType.STATE,
        attitude=attitude,
        attitude_rate=rate,
        body_rate=rate,
        substage_attitude=zero,
        position=zero,
        velocity=zero,
        disturbance=zero,
        applied_torque=zero,
    )


@pytest.mark.bench
def test_a_state_of_1e300_is_rejected_by_the_running_controller(tmp_path):
    """Finding: a STATE with 1e300 values poisoned the SMDO (D_hat NaN) and the bridge then refused
    every COMMAND. Now the controller rejects it before the SMDO and does not answer it (a reply
    would carry a step a forger chose); every COMMAND stays finite and the loop goes on. A STATE
    outside the envelope is rejected on arrival (``implausible``, on the link), a jump no body can
    make when it is processed (``measurement_rejected``)."""
    peer = _socket()
    me = f"127.0.0.1:{peer.getsockname()[1]}"
    proc, controller = _spawn(
        "controller_client.client",
        ["--scenario", "demo_realtime", "--bridge", me, "--out", str(tmp_path), "--poll", "block"],
    )
    commands, bad = {}, (100, 101, 250, 300)
    try:
        attitude, rate = np.zeros(3), np.zeros(3)
        for k in range(400):
            if k in (100, 101, 250):
                values = _state_values([0.0, 0.0, 1e300], [1e300, -1e300, 1e300])
            elif k == 300:
                values = _state_values(attitude, rate + [0.0, 0.0, 5.0])  # 5000 rad/s^2: no body can
            else:
                values = _state_values(attitude, rate)
            sent = encode(MessageType.STATE, k + 1, k, int(k * 1e6), values=values)
            controller_reply = None
            for _ in range(1 if k in bad else 3):  # a datagram lost on a loaded machine: resend
                peer.sendto(sent, controller)
                try:
                    controller_reply = decode(peer.recv(4096), {MessageType.COMMAND})
                    break
                except TimeoutError:
                    continue
            if k in bad:
                assert controller_reply is None, k  # never answered
            else:
                assert controller_reply is not None and controller_reply.step == k
                commands[k] = controller_reply
        peer.sendto(encode(MessageType.CONTROL, 401, 0, 0, code=ControlCode.STOP), controller)
    finally:
        peer.close()
    assert _finish(proc) == EXIT_OK
    torque = np.array([c.field("torque") for c in commands.values()])
    estimate = np.array([c.field("disturbance_estimate") for c in commands.values()])
    assert len(commands) == 400 - len(bad)
    assert np.isfinite(torque).all() and np.isfinite(estimate).all()
    report = json.loads((tmp_path / "controller.json").read_text())
    assert report["rejected_measurements"] == 4 and report["observer_resets"] == 0
    reasons = {r: n for r, n in report["links"]["state"]["rejected_by_reason"].items() if n}
    assert reasons == {"implausible": 3}
    kinds = [(e["kind"], e.get("reason")) for e in report["events"] if e["kind"] == "measurement_rejected"]
    assert kinds == [("measurement_rejected", "attitude_bound")]  # 4 in 0.3 s: one event


def test_the_adversarial_benchmark_in_process_finds_nothing():
    """bench/bench_adversarial.py's in-process part, short (the benchmark runs 1,000 sequences)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "bench_adversarial", ROOT / "bench" / "bench_adversarial.py"
    )
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    servo = bench.servo(10, seed=2)
    assert servo["nonfinite_values"] == 0 and servo["angles_beyond_travel"] == 0
    plant = bench.plant(20, seed=2)
    assert (
        plant["nonfinite_state_values"] == 0
        and plant["wrong_decisions"] == 0
        and plant["torques_refused"] > 100
    )
    controller = bench.controller(10, seed=2)
    assert controller["nonfinite_commands"] == 0
    assert controller["absurd_accepted"] == 0 and controller["plausible_rejected"] == 0


def _command(torque) -> np.ndarray:
    zero = np.zeros(3)
    return payload(
        MessageType.COMMAND,
        torque=torque,
        disturbance_estimate=zero,
        reference=zero,
        reference_rate=zero,
        bound=zero,
    )


class _Events:
    def __init__(self) -> None:
        self.events: list[tuple[str, dict]] = []

    def event(self, kind: str, sim_time_s: float, **detail) -> None:
        self.events.append((kind, detail))


def test_a_non_finite_command_is_never_sent_and_fails_the_controller():
    """A law that returns a non-finite torque (a user-supplied one: the compiled laws replace it
    with zero): the COMMAND is not sent, ``command_nonfinite`` is recorded (rate-limited), and the
    client's exit code will be 3."""
    from controller_client.client import ControllerGates

    gates = ControllerGates(load_scenario("demo_realtime"))
    node = _Events()
    zero = np.zeros(3)
    good = payload(
        MessageType.COMMAND,
        torque=zero,
        disturbance_estimate=zero,
        reference=zero,
        reference_rate=zero,
        bound=zero,
    )
    bad = good.copy()
    bad[0, 2] = np.nan
    assert gates.command_finite(node, good, 0.0, 0)  # type: ignore[arg-type]
    assert not gates.command_finite(node, bad, 0.001, 1)  # type: ignore[arg-type]
    assert not gates.command_finite(node, bad, 0.002, 2)  # type: ignore[arg-type]
    assert gates.nonfinite_commands == 2
    assert node.events == [("command_nonfinite", {"step": 1, "fields": ["torque"], "count": 1})]


@pytest.mark.bench
def test_the_bridge_counts_controller_silence_and_clipped_commands(tmp_path):
    """A standalone bridge: 50 commands, 0.4 s of silence (beyond its 100 ms peer timeout), then
    commands again from step 450, one of them 1e300 N m. The silence is failsafe time in simulated
    seconds (steps 50 to 449: 0.4 s); the absurd command is clipped, counted, and every DELIVERED
    is finite and within the servos' reach."""
    import time

    peer = _socket()
    proc, bridge = _spawn(
        "servo_bridge.bridge",
        ["--backend", "bldc", "--plant", f"127.0.0.1:{peer.getsockname()[1]}", "--out", str(tmp_path)],
    )
    delivered = []
    try:
        steps = [*range(50), *range(450, 500)]
        for seq, step in enumerate(steps, start=1):
            if step == 450:
                time.sleep(0.4)
            torque = [0.0, 1e300, 0.0] if step == 460 else [1e4, 0.0, 0.0]
            values = _command(torque)
            peer.sendto(encode(MessageType.COMMAND, seq, step, step * 1_000_000, values=values), bridge)
            delivered.append(decode(peer.recv(4096), {MessageType.DELIVERED}).field("delivered"))
        peer.sendto(encode(MessageType.CONTROL, len(steps) + 1, 0, 0, code=ControlCode.STOP), bridge)
    finally:
        peer.close()
    assert _finish(proc) == EXIT_OK
    report = json.loads((tmp_path / "bridge.json").read_text())
    assert report["failsafe_s"] == pytest.approx(0.4) and report["failsafe_longest_s"] == pytest.approx(0.4)
    assert report["commands_clipped"] == 1
    assert np.isfinite(delivered).all() and np.abs(delivered).max() <= 4e5


@pytest.mark.bench
def test_a_forged_applied_torque_beyond_the_actuations_reach_is_refused(tmp_path):
    """Under brakes the law and the SMDO take STATE's applied_torque as what the plant applied. A
    finite forgery (1e6 or 1e12 N m of yaw, where the heavy canopy's brakes make 9.2e3) used to
    drive D_hat to 1e11 N m unseen; it is refused on arrival (``implausible``, never answered),
    while an applied torque the brakes can make is used."""
    from hil.config.scenario import build_actuation, load_scenario
    from hil.core.actuation import applied_reach

    reach = applied_reach(build_actuation(load_scenario("demo_brakes")))
    assert 9.2e3 < reach < 1e6
    peer = _socket()
    me = f"127.0.0.1:{peer.getsockname()[1]}"
    proc, controller = _spawn(
        "controller_client.client",
        ["--scenario", "demo_brakes", "--bridge", me, "--out", str(tmp_path), "--poll", "block"],
    )
    forged = {100: 1e12, 150: 1e6, 200: -1e12}
    estimates = []
    try:
        for k in range(300):
            values = _state_values(np.zeros(3), np.zeros(3))
            applied = np.array([0.0, 0.0, forged.get(k, 5e3)])
            values[INDEX[MessageType.STATE]["applied_torque"]] = applied
            sent = encode(MessageType.STATE, k + 1, k, int(k * 1e6), values=values)
            reply = None
            for _ in range(1 if k in forged else 3):  # a datagram lost on a loaded machine: resend
                peer.sendto(sent, controller)
                try:
                    reply = decode(peer.recv(4096), {MessageType.COMMAND})
                    break
                except TimeoutError:
                    continue
            if k in forged:
                assert reply is None, k  # never answered
            else:
                assert reply is not None and reply.step == k
                estimates.append(reply.field("disturbance_estimate"))
        peer.sendto(encode(MessageType.CONTROL, 301, 0, 0, code=ControlCode.STOP), controller)
    finally:
        peer.close()
    assert _finish(proc) == EXIT_OK
    assert np.abs(np.array(estimates)).max() < 1e6  # the forgeries never reached the SMDO
    report = json.loads((tmp_path / "controller.json").read_text())
    reasons = {r: n for r, n in report["links"]["state"]["rejected_by_reason"].items() if n}
    assert reasons == {"implausible": 3}
    kinds = [(e["kind"], e.get("reason")) for e in report["events"] if e["kind"] == "measurement_rejected"]
    assert kinds == [("measurement_rejected", "applied_torque_bound")]  # 3 in 0.1 s: one event


@pytest.mark.bench
def test_a_peer_waits_for_its_first_datagram_longer_than_for_a_silent_one(tmp_path):
    """A controller that is ready before the plant (a 9-DOF plant compiling on a loaded host took
    60 s) waits --start-timeout-s for its first state, not --exit-after-s: it used to give up 30 s
    after its own READY while the launcher still waited for the plant. Alive after 4 exit-after
    periods (a busy host only delays an exit), then it gives up by itself: peer_lost, exit 3."""
    proc, _ = _spawn(
        "controller_client.client",
        ["--scenario", "demo_realtime", "--bridge", "127.0.0.1:9", "--out", str(tmp_path), "--poll", "block",
         "--exit-after-s", "0.25", "--start-timeout-s", "2"],
    )  # fmt: skip
    time.sleep(1.0)
    alive = proc.poll() is None
    code = _finish(proc)
    assert alive
    assert code == EXIT_LOOP_FAILED
    report = json.loads((tmp_path / "controller.json").read_text())
    lost = [e for e in report["events"] if e["kind"] == "peer_lost"]
    assert len(lost) == 1 and lost[0]["silent_s"] >= 2.0
