"""The MAVLink servo backend through the vehicle stand-in: real MAVLink 2 bytes on loopback."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from hil.bench.launcher import Bench, run_bench
from hil.bench.options import BenchError, BenchOptions
from hil.config.loading import ConfigError
from hil.io.protocol import ControlCode

QUIET = {"log": lambda *_: None}


def options(tmp_path, **kw) -> BenchOptions:
    base = {
        "scenario": "mavlink_no_fault",
        "backend": "mavlink",
        "out": str(tmp_path / "run"),
        "rerun": "off",
    }
    return BenchOptions(**{**base, **kw})


@pytest.mark.bench
def test_lockstep_through_the_stand_in_keeps_the_bound(tmp_path):
    summary = run_bench(options(tmp_path, mode="lockstep", duration=2.0), **QUIET)
    assert summary["steps"] == 2000 and summary["missed_frames"] == 0
    assert summary["tracking"]["time_outside_bound_s"] == 0.0
    assert summary["vehicle"]["do_set_servo"] >= 3 * 2000 and summary["vehicle"]["refused"] == 0


def _gain(run_dir) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares gain of the yaw servo torque against the command after 1 s, both averaged
    over 50 ms: the SMDO's chatter is faster than the servo, and would otherwise read as gain loss."""
    bridge = np.load(run_dir / "bridge.npz")
    t = bridge["step"] * 0.001
    cmd, servo = bridge["commanded"][:, 2], bridge["servo"][:, 2]
    kernel = np.ones(50) / 50
    c, s = np.convolve(cmd, kernel, "same"), np.convolve(servo, kernel, "same")
    window = (t > 1.0) & (t < t[-1] - 0.05)
    return float(s[window] @ c[window] / (c[window] @ c[window])), t, cmd, servo


@pytest.mark.bench
def test_delivered_torque_comes_from_the_servos_not_the_command(tmp_path):
    """The stand-in's yaw servo moves only half way from 0.5 s (an injected fault, simulated time)
    and lags the command: the bridge reports what the servo did, not the command echoed back."""
    run_bench(options(tmp_path / "healthy", mode="lockstep", duration=2.0), **QUIET)
    faulty = options(
        tmp_path / "faulty", mode="lockstep", duration=2.0, vehicle_args=["--fault", "3:scale=0.5@0.5"]
    )
    run_bench(faulty, **QUIET)
    healthy_gain, t, cmd, servo = _gain(tmp_path / "healthy" / "run")
    faulty_gain, *_ = _gain(tmp_path / "faulty" / "run")
    # In lockstep the stand-in runs its servos on the simulated clock (SYSTEM_TIME from the bridge),
    # so both gains repeat run after run: 0.990 and 0.501 measured. On the wall clock they moved
    # with the lockstep's speed (0.41-0.50 faulty, 0.74 healthy in a host stall). An echoed command,
    # or a fault that did not act, would read about 1.0.
    assert 0.97 < healthy_gain < 1.01, healthy_gain
    assert 0.48 < faulty_gain < 0.52, faulty_gain
    early = (t > 0.1) & (np.abs(cmd) > 2e4)
    assert np.abs(servo[early] - cmd[early]).max() > 500.0  # quantised to 1 us and lagging: no echo


@pytest.mark.bench
def test_a_refused_do_set_servo_is_a_clear_error_and_an_event(tmp_path):
    vehicle = tmp_path / "motor.toml"
    from hil.config.scenario import SCENARIO_DIR

    text = (SCENARIO_DIR.parent / "vehicles" / "standin.toml").read_text()
    vehicle.write_text(text.replace("servo = 3\nfunction = 1", "servo = 3\nfunction = 33"))  # a motor output
    with pytest.raises(BenchError) as info:
        run_bench(options(tmp_path, duration=1.0, vehicle=str(vehicle)), **QUIET)
    message = str(info.value)
    assert "refused MAV_CMD_DO_SET_SERVO for servo 3" in message and "SERVO3_FUNCTION" in message
    events = json.loads((tmp_path / "run" / "bridge.json").read_text())["events"]
    assert any(e["kind"] == "servo_refused" and e["servo"] == 3 for e in events)


def test_a_bad_vehicle_file_names_file_field_and_reason(tmp_path):
    from hil.config.scenario import SCENARIO_DIR

    bad = tmp_path / "bad.toml"
    bad.write_text(
        (SCENARIO_DIR.parent / "vehicles" / "standin.toml").read_text().replace("servo = 2", "servo = 40")
    )
    with pytest.raises(ConfigError) as info:
        Bench(options(tmp_path, vehicle=str(bad)))
    assert "bad.toml" in str(info.value) and "channels.1.servo" in str(info.value)


@pytest.mark.parametrize(
    ("bridge_key", "vehicle_key", "works"),
    [("same", "same", True), (None, "same", False), ("same", None, False), ("same", "other", False)],
)
@pytest.mark.bench
def test_signing_refuses_unsigned_and_wrongly_signed_on_both_sides(tmp_path, bridge_key, vehicle_key, works):
    keys = {"same": tmp_path / "key", "other": tmp_path / "other"}
    keys["same"].write_text("parafoil bench key")
    keys["other"].write_text("somebody else's key")
    extra = {"bridge": ["--signing-key", str(keys[bridge_key])]} if bridge_key else {}
    vehicle_args = ["--signing-key", str(keys[vehicle_key])] if vehicle_key else []
    opts = options(tmp_path, mode="lockstep", duration=0.5, vehicle_args=vehicle_args)
    opts.extra = extra
    if works:
        summary = run_bench(opts, **QUIET)
        assert summary["tracking"]["finite"] and summary["vehicle"]["signing"]["good"] > 1000
        return
    with pytest.raises(BenchError) as info:
        run_bench(opts, **QUIET)
    time.sleep(0.5)
    vehicle = json.loads((tmp_path / "run" / "vehicle.json").read_text())
    if bridge_key is None:  # the vehicle refuses the bridge's unsigned commands
        assert vehicle["signing"]["rejected"] > 0 and vehicle["signing"]["bad"] == 0
        assert vehicle["do_set_servo"] == 0
        assert "SET_MESSAGE_INTERVAL" in str(info.value)
    elif vehicle_key is None:  # the bridge refuses the vehicle's unsigned heartbeats
        assert "refused by signing" in str(info.value) and "HEARTBEAT" in str(info.value)
    else:  # wrong key: both refuse
        assert vehicle["signing"]["bad"] > 0 and vehicle["signing"]["rejected"] > 0
        assert vehicle["do_set_servo"] == 0


@pytest.mark.bench
def test_heartbeat_loss_makes_the_bridge_fail_safe(tmp_path):
    bench = Bench(options(tmp_path, duration=2.0))
    bench.start()
    bench.control(ControlCode.START)
    time.sleep(0.8)
    killed = time.time_ns()
    bench.procs["vehicle"].kill()
    bench.wait()
    summary = bench.collect()
    lost = [e for e in summary["events"] if e["kind"] == "vehicle_link_lost" and e["wall_time_ns"] > killed]
    assert len(lost) == 1 and lost[0]["process"] == "bridge" and lost[0]["failsafe"] == "servos to trim"
    detection_s = (lost[0]["wall_time_ns"] - killed) / 1e9
    assert detection_s < 0.1 + 0.4  # the feedback timeout (100 ms) plus slack for a host stall
    bridge = np.load(tmp_path / "run" / "bridge.npz")
    after = bridge["step"] * 0.001 > lost[0]["sim_time_s"] + 0.01
    assert np.all(bridge["servo"][after] == 0.0)  # failsafe: no torque is taken from a dead link


@pytest.mark.bench
def test_manual_mode_from_the_vehicle_rc_input(tmp_path):
    """RC channel 5 high switches to manual at 0.6 s; the yaw stick (channel 4) at 1800 us is 60 %
    of the 2e5 N m full torque: the servos move to it, whatever the controller says."""
    args = ["--rc", "5=1900@0.6", "--rc", "4=1800@0.6"]
    summary = run_bench(options(tmp_path, mode="lockstep", duration=1.5, vehicle_args=args), **QUIET)
    kinds = [e["kind"] for e in summary["events"] if e["process"] == "bridge"]
    assert "manual_mode" in kinds
    bridge = np.load(tmp_path / "run" / "bridge.npz")
    late = bridge["step"] * 0.001 > 1.2
    assert np.allclose(bridge["servo"][late, 2], 0.6 * 2e5, rtol=0.01)


@pytest.mark.bench
def test_a_silent_controller_sends_the_vehicle_servos_to_neutral(tmp_path):
    bench = Bench(options(tmp_path, duration=2.0))
    bench.start()
    bench.control(ControlCode.START)
    time.sleep(0.8)
    bench.procs["controller"].kill()
    bench.wait()
    summary = bench.collect()
    kinds = [(e["process"], e["kind"]) for e in summary["events"]]
    assert ("bridge", "controller_silent") in kinds and ("bridge", "servos_neutral") in kinds


@pytest.mark.bench
def test_the_stand_in_on_the_simulated_clock_moves_only_when_told_the_time(tmp_path):
    """`hil fake-vehicle --clock sim` over real MAVLink bytes: the servo follows its first-order
    lag (time constant 4 ms) step by step of the SYSTEM_TIME it is sent, reports once per step,
    and does not move while no time is sent, however long the wall clock runs."""
    import subprocess
    import sys

    from hil.bench.options import free_ports
    from servo_bridge.mavlink_link import connect, mavlink

    port = free_ports(1)[0]
    proc = subprocess.Popen(
        [sys.executable, "-m", "servo_bridge.fake_vehicle", "--device", f"udpin:127.0.0.1:{port}",
         "--clock", "sim", "--duration", "30"],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert proc.stdout.readline().startswith("READY fake-vehicle")
        conn = connect(f"udpout:127.0.0.1:{port}", 255, 190)

        def command(cmd, *params):
            conn.mav.command_long_send(1, 1, cmd, 0, *[*params, 0, 0, 0, 0, 0, 0, 0][:7])

        conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        assert conn.recv_match(type="HEARTBEAT", blocking=True, timeout=5) is not None
        command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, 1000)
        assert conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=5).result == 0
        command(mavlink.MAV_CMD_DO_SET_SERVO, 3, 1600)  # 100 us from trim (slew allows 200 us/ms)
        outputs = []
        for k in range(1, 11):
            conn.mav.system_time_send(k * 1000, k)  # the end of step k, 1 ms steps
            msg = conn.recv_match(type="SERVO_OUTPUT_RAW", blocking=True, timeout=5)
            outputs.append(msg.servo3_raw)
        expected = [round(1500 + 100 * (1 - 0.75**k)) for k in range(1, 11)]  # 1 - h/tau = 0.75
        assert outputs == expected
        time.sleep(0.3)  # no time sent: nothing moves, nothing is reported
        assert conn.recv_match(type="SERVO_OUTPUT_RAW", blocking=False) is None
        conn.mav.system_time_send(11_000, 11)
        assert conn.recv_match(type="SERVO_OUTPUT_RAW", blocking=True, timeout=5).servo3_raw == round(
            1500 + 100 * (1 - 0.75**11)
        )
    finally:
        proc.terminate()
        proc.wait(timeout=10)
