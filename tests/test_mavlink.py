"""The MAVLink servo bridge against the stand-in of a stock ArduPilot, over real MAVLink 2 bytes on
loopback: start-up as the vehicle allows, feedback that says what it is, the vehicle-side
failsafe, links that survive, `hil run --device`, the vehicle file checked against the vehicle,
signing, RC override by function."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from host_load import EXIT_S, HostWatch

from hil.bench.launcher import Bench, run_bench
from hil.bench.options import BenchError, BenchOptions
from hil.bench.summary import print_summary
from hil.config.loading import ConfigError
from hil.config.vehicle import load_vehicle
from hil.io.protocol import ControlCode
from servo_bridge.mavlink_backend import VehicleError
from servo_bridge.mavlink_testing import Client, StandIn, drive, make_servos, parameter_file_for, vehicle_file

QUIET = {"log": lambda *_: None}


def options(tmp_path, **kw) -> BenchOptions:
    base = {
        "scenario": "mavlink_no_fault",
        "backend": "mavlink",
        "out": str(tmp_path / "run"),
        "rerun": "off",
    }
    return BenchOptions(**{**base, **kw})


def bridge_events(run: Path) -> list[dict]:
    return json.loads((run / "bridge.json").read_text())["events"]


# --- end to end on a stock vehicle ---------------------------------------------------------------
@pytest.mark.bench
def test_lockstep_end_to_end_on_a_stock_vehicle_at_the_rate_it_grants(tmp_path):
    """Stock ArduPlane parameters plus SERVO9..11_FUNCTION = 1, nothing else: the 1 ms request is
    DENIED (the default 50 Hz loop), the bridge falls back to 25 ms, says why, and commands every
    25 control steps. At the end it leaves the servos at trim."""
    summary = run_bench(options(tmp_path, mode="lockstep", duration=1.5), **QUIET)
    run = tmp_path / "run"
    changed = summary["vehicle"]["changed_from_stock"]
    assert changed == {"SERVO9_FUNCTION": 1, "SERVO10_FUNCTION": 1, "SERVO11_FUNCTION": 1}
    assert summary["steps"] == 1500 and summary["missed_frames"] == 0
    m = summary["mavlink"]
    assert m["control_rate_hz"] == 1000 and m["vehicle_rate_hz"] == 40 and m["command_every_steps"] == 25
    stream = m["streams"]["SERVO_OUTPUT_RAW"]
    assert stream["asked_ms"] == 1 and stream["granted_ms"] == 25 and stream["denied_ms"] == [1, 24]
    assert stream["statustext"] == "Requested rate for message ID 36 too fast. Increase SCHED_LOOP_RATE"
    assert m["feedback"] == "output_echo" and "not a measurement" in m["feedback_meaning"]
    assert m["echo_delay"]["changes_seen"] >= 50 and m["echo_delay"]["control_steps"]["max"] == 0
    assert m["link_losses"] == 0 and summary["vehicle"]["rc_override"] >= 60
    kinds = {e["kind"]: e for e in bridge_events(run)}
    assert "SCHED_LOOP_RATE = 50" in kinds["vehicle_rate_limited"]["limited_by"]
    assert kinds["vehicle_ready"]["vehicle_rate_hz"] == 40
    assert summary["tracking"]["finite"]
    assert {summary["vehicle"]["outputs"][s] for s in ("9", "10", "11")} == {1500.0}  # trim at exit
    from mcap.reader import make_reader  # the MCAP says what the feedback is, in its events

    with open(run / "run.mcap", "rb") as f:
        events = [m.data for _, c, m in make_reader(f).iter_messages() if c.topic == "/events"]
    ready = [e for e in events if b"vehicle_ready" in e]
    assert ready and b"output_echo" in ready[0] and b"not a measurement" in ready[0]


@pytest.mark.bench
def test_realtime_end_to_end_with_the_echo_delay_measured(tmp_path):
    summary = run_bench(options(tmp_path, duration=1.5), **QUIET)
    m = summary["mavlink"]
    assert m["vehicle_rate_hz"] == 40 and m["link_losses"] == 0
    assert m["echo_delay"]["changes_seen"] >= 25
    # the echo comes at the stand-in's next 20 ms loop tick and 25 ms stream slot
    assert 0 < m["echo_delay"]["ms"]["p50"] < 100, m["echo_delay"]
    lines: list[str] = []  # `hil run` prints the block: device, feedback, rates, counts, echo delay
    print_summary(summary, lines.append)
    block = "\n".join(line for line in lines if "mavlink:" in line or "commands sent" in line)
    assert f"mavlink: {m['device']}, command {m['command']}, feedback output_echo" in block, lines
    assert "vehicle 40 Hz" in block and f"commands sent {m['commands_sent']}," in block
    assert f"echo delay p50 {m['echo_delay']['ms']['p50']:.1f} ms" in block


def _gain(run_dir) -> float:
    """Least-squares gain of the yaw servo torque against the command after 0.5 s, both averaged
    over 50 ms (the SMDO's chatter is faster than the servo)."""
    bridge = np.load(run_dir / "bridge.npz")
    t = bridge["step"] * 0.001
    kernel = np.ones(50) / 50
    c = np.convolve(bridge["commanded"][:, 2], kernel, "same")
    s = np.convolve(bridge["servo"][:, 2], kernel, "same")
    window = (t > 0.5) & (t < t[-1] - 0.05)
    return float(s[window] @ c[window] / (c[window] @ c[window]))


@pytest.mark.bench
def test_a_measured_servo_position_is_a_feedback_source_of_its_own(tmp_path):
    """feedback = "servo_position" with the stand-in's labelled servo model (SPOSn): an injected
    half-gain fault on the yaw servo shows in the delivered torque (gain 0.5), where the output
    echo of the same run would read 1.0. Loop 800 (1 ms granted, about 385 Hz sent)."""
    vehicle = vehicle_file(tmp_path, feedback='"servo_position"')
    args = ["--param", "SCHED_LOOP_RATE=800", "--servo-model", "lag", "--fault", "11:scale=0.5@0.3"]
    summary = run_bench(
        options(tmp_path, mode="lockstep", duration=1.2, vehicle=vehicle, vehicle_args=args), **QUIET
    )
    assert (
        summary["mavlink"]["feedback"] == "servo_position" and summary["mavlink"]["vehicle_rate_hz"] == 1000
    )
    gain = _gain(tmp_path / "run")
    assert 0.45 < gain < 0.55, gain


# --- the vehicle checked, refused with a reason ----------------------------------------------------
@pytest.mark.bench
def test_a_vehicle_that_does_not_match_the_file_is_refused_naming_the_parameter(tmp_path):
    with pytest.raises(BenchError) as info:
        run_bench(options(tmp_path, duration=1.0, vehicle_args=["--param", "SERVO9_FUNCTION=0"]), **QUIET)
    assert "SERVO9_FUNCTION is 0 on the vehicle, 1 in the file" in str(info.value)
    assert any(e["kind"] == "vehicle_mismatch" for e in bridge_events(tmp_path / "run"))


@pytest.mark.bench
def test_a_manual_switch_on_at_start_is_an_error_not_a_takeover(tmp_path):
    """SITL holds RC channel 5 at 1800: a file that uses it as the manual switch is refused at start."""
    with pytest.raises(BenchError) as info:
        run_bench(options(tmp_path, duration=1.0, vehicle=vehicle_file(tmp_path, mode_channel=5)), **QUIET)
    assert "manual-mode switch (RC channel 5) is on at start: 1800 us" in str(info.value)


@pytest.mark.bench
def test_do_set_servo_refused_by_the_vehicle_is_a_clear_error_with_its_statustext(tmp_path):
    vehicle = vehicle_file(tmp_path, command='"do_set_servo"', check_parameters="false")
    with pytest.raises(BenchError) as info:
        run_bench(
            options(tmp_path, duration=1.0, vehicle=vehicle, vehicle_args=["--param", "SERVO9_FUNCTION=4"]),
            **QUIET,
        )
    message = str(info.value)
    assert "result 4" in message and "ServoRelayEvent: Channel 9 is already in use" in message
    assert "SERVO9_FUNCTION" in message


def test_a_vehicle_file_that_cannot_work_is_refused_before_anything_starts(tmp_path):
    from hil.config.loading import PACKAGE_DIR

    text = (PACKAGE_DIR / "vehicles" / "standin.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("servo = 10\n", "servo = 40\n"))
    with pytest.raises(ConfigError) as info:
        Bench(options(tmp_path, vehicle=str(bad)))
    assert "bad.toml" in str(info.value) and "channels.1.servo" in str(info.value)
    motor = tmp_path / "motor.toml"  # a throttle output cannot be driven by an RC override
    motor.write_text(text.replace("servo = 11\nfunction = 1", "servo = 11\nfunction = 70"))
    with pytest.raises(ConfigError) as info:
        load_vehicle(motor)
    assert "motor.toml" in str(info.value) and "servo 11 has function 70" in str(info.value)


@pytest.mark.bench
def test_rc_override_never_takes_a_flight_input_unasked(tmp_path):
    """Roll on output 1 as RCPassThru would mean overriding RC input 1, ArduPlane's RCMAP_ROLL."""
    from hil.config.loading import PACKAGE_DIR

    text = (PACKAGE_DIR / "vehicles" / "standin.toml").read_text()
    path = tmp_path / "roll_on_1.toml"
    path.write_text(text.replace("servo = 9\n", "servo = 1\n"))
    vehicle = StandIn("--params", parameter_file_for(tmp_path, str(path)))
    try:
        with pytest.raises(VehicleError) as info:
            make_servos(vehicle.device, tmp_path / "b", vehicle=str(path))
        assert "RC input 1, which is the vehicle's RCMAP_ROLL" in str(info.value)
    finally:
        vehicle.stop()


@pytest.mark.bench
def test_only_the_configured_system_counts_as_the_vehicle(tmp_path):
    vehicle = StandIn("--params", parameter_file_for(tmp_path), "--param", "SYSID_THISMAV=7")
    try:
        with pytest.raises(VehicleError) as info:
            make_servos(vehicle.device, tmp_path / "b", wait_s=2.0)
        assert "no HEARTBEAT" in str(info.value) and "another system or component than 1/1" in str(info.value)
    finally:
        vehicle.stop()


@pytest.mark.bench
def test_servo_output_raw_port_1_carries_outputs_17_to_32(tmp_path):
    from hil.config.loading import PACKAGE_DIR

    text = (PACKAGE_DIR / "vehicles" / "standin.toml").read_text().replace("servo = 11\n", "servo = 17\n")
    path = tmp_path / "wide.toml"
    path.write_text(text.replace('command = "rc_override"', 'command = "do_set_servo"'))
    vehicle = StandIn("--params", parameter_file_for(tmp_path, str(path)))
    try:
        servos, _ = make_servos(vehicle.device, tmp_path / "b", vehicle=str(path))
        drive(servos, 0.5)
        commanded = servos.echo.sent[-1][2] if servos.echo.sent else None
        time.sleep(0.1)
        servos._pump()
        assert servos.feedback[17] not in (0.0, 1500.0)  # yaw moved: read from port 1
        assert commanded is None or servos.feedback[17] == commanded[2] or servos.echo.delays_s
        servos.close()
    finally:
        vehicle.stop()


# --- links that survive ----------------------------------------------------------------------------
@pytest.mark.bench
@pytest.mark.parametrize("kind", ["udp", "tcp"])
def test_a_vehicle_killed_and_restarted_fails_safe_then_resumes(tmp_path, kind, capfd):
    """Targets: failsafe within 150 ms of kill -9 of the vehicle, resume within 2 s of its first
    heartbeat after the restart. The 150 ms count from the vehicle's death (its exit reaped: on a
    loaded host a killed process waits for a CPU to die, measured up to 150 ms, and its TCP link
    closes only then), with the loop's own worst step gap added (a host stall delays the bridge's
    check, not the vehicle's). The 2 s are judged against the host check's timer probe over the
    restart: later only by the host's stall, the test skips with the figures."""
    params = parameter_file_for(tmp_path)
    vehicle = StandIn("--params", params, kind=kind)
    servos, node = make_servos(vehicle.device, tmp_path / "b")
    try:
        drive(servos, 0.5)
        assert not servos.in_failsafe
        vehicle.kill()  # kill -9, and reaped
        killed = time.monotonic()
        rows = drive(servos, 2.0, t0=0.5, until=lambda: servos.in_failsafe)
        detected = next(r[0] for r in rows if r[2]) - killed
        worst_gap = max(r[1] for r in rows)
        assert detected < 0.150 + worst_gap, (detected, worst_gap)
        with HostWatch(6.0) as watch:
            vehicle.start()  # the same port
            drive(servos, 6.0, t0=2.5, until=lambda: not servos.in_failsafe)
            assert not servos.in_failsafe
            recovered = [e for e in node.events if e["kind"] == "vehicle_link_recovered"]
            assert len(recovered) == 1
            watch.judge(recovered[0]["after_heartbeat_ms"], 2000.0, "resumed after the first heartbeat")
        lost = [e for e in node.events if e["kind"] == "vehicle_link_lost"]
        assert len(lost) == 1 and lost[0]["failsafe"] == "servos to trim"
        drive(servos, 0.3, t0=9.0)
        assert (
            not servos.in_failsafe and servos.report()["streams"]["SERVO_OUTPUT_RAW"]["requested_again"] >= 1
        )
        print(
            f"{kind}: failsafe {detected * 1e3:.0f} ms, resumed {recovered[0]['after_heartbeat_ms']:.0f} ms"
        )
    finally:
        servos.close()
        vehicle.stop()
    out = capfd.readouterr().out
    assert "EOF" not in out and "Connection reset" not in out  # pymavlink's prints never reach stdout


@pytest.mark.bench
def test_a_vehicle_that_stalls_fails_safe_and_resumes_when_its_feedback_returns(tmp_path):
    """SIGSTOP of the vehicle for 0.4 s: failsafe, then the feedback comes back by itself and ends
    it, with no new set-up (the streams were never lost)."""
    vehicle = StandIn("--params", parameter_file_for(tmp_path))
    servos, node = make_servos(vehicle.device, tmp_path / "b")
    try:
        drive(servos, 0.3)
        with HostWatch(3.0) as watch:  # the host's stalls from the stop to the recovery
            vehicle.proc.send_signal(signal.SIGSTOP)
            drive(servos, 0.4, t0=0.3)
            assert servos.in_failsafe
            vehicle.proc.send_signal(signal.SIGCONT)
            drive(servos, 2.0, t0=0.7, until=lambda: not servos.in_failsafe)
            assert not servos.in_failsafe
            recovered = [e for e in node.events if e["kind"] == "vehicle_link_recovered"]
            assert len(recovered) == 1 and recovered[0]["lost_for_ms"] > 300
            watch.judge(recovered[0]["lost_for_ms"], 1500.0, "the failsafe after a 0.4 s stop")
        assert "requested_again" not in servos.report()["streams"]["SERVO_OUTPUT_RAW"]
    finally:
        servos.close()
        vehicle.stop()


def _bridge_process(device: str, vehicle: str, out: Path) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-m", "servo_bridge.mavlink_testing", device, "30", vehicle, str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    line = proc.stdout.readline()
    assert line.startswith("DRIVING"), line + proc.stderr.read()
    return proc


def _outputs(client: Client) -> tuple:
    return tuple(client.output(s) for s in (9, 10, 11))


@pytest.mark.bench
def test_kill_9_of_the_bridge_returns_the_servos_to_the_pilot_by_the_vehicle_itself(tmp_path):
    """Target: with rc_override (the default) the vehicle drops the overrides RC_OVERRIDE_TIME (3 s,
    stock) after the last one and the outputs follow the pilot's RC input (here 1600 us, to tell it
    from trim): within 3.5 s of kill -9, and not before the override time."""
    pilot = ["--rc", "9=1600", "--rc", "10=1600", "--rc", "11=1600"]
    vehicle = StandIn("--params", parameter_file_for(tmp_path), *pilot)
    try:
        bridge = _bridge_process(vehicle.device, "standin", tmp_path / "b")
        client = Client(vehicle.device)
        time.sleep(1.0)
        assert _outputs(client) != (1600, 1600, 1600)  # the bridge drives them
        with HostWatch(5.0) as watch:  # the host's stalls over the override time
            bridge.kill()
            killed = time.monotonic()
            bridge.wait(EXIT_S)
            while _outputs(client) != (1600, 1600, 1600) and time.monotonic() - killed < 6.0:
                time.sleep(0.01)
            back_s = time.monotonic() - killed
            assert back_s > 2.9, back_s  # not before the override time, however loaded the host
            watch.judge(back_s * 1e3, 3500.0, "the pilot's outputs back after kill -9")
        client.close()
    finally:
        vehicle.stop()


@pytest.mark.bench
def test_do_set_servo_outputs_hold_after_kill_9_and_trim_on_sigterm(tmp_path):
    """The other row of the table: DO_SET_SERVO pulses hold for ever after kill -9 (why it is not
    the default); and an orderly exit (SIGTERM) commands trim before the process ends."""
    vehicle_path = vehicle_file(tmp_path, command='"do_set_servo"')
    vehicle = StandIn("--params", parameter_file_for(tmp_path))
    try:
        client = Client(vehicle.device)
        bridge = _bridge_process(vehicle.device, vehicle_path, tmp_path / "b")
        time.sleep(0.8)
        bridge.kill()
        bridge.wait(EXIT_S)
        time.sleep(0.2)
        held = _outputs(client)
        assert held != (1500, 1500, 1500)
        time.sleep(4.0)  # past any override time
        assert _outputs(client) == held
        bridge = _bridge_process(vehicle.device, vehicle_path, tmp_path / "c")
        time.sleep(0.8)
        assert _outputs(client) != (1500, 1500, 1500)
        bridge.send_signal(signal.SIGTERM)
        bridge.wait(EXIT_S)
        assert _outputs(client) == (1500, 1500, 1500)
        client.close()
    finally:
        vehicle.stop()


# --- hil run --device, signing -------------------------------------------------------------------
@pytest.mark.bench
def test_hil_run_reaches_a_vehicle_given_by_device_and_signing_key(tmp_path):
    key = tmp_path / "key"
    key.write_text("parafoil bench key")
    vehicle = StandIn("--params", parameter_file_for(tmp_path), "--signing-key", str(key), kind="tcp")
    try:
        opts = options(tmp_path, duration=1.0, device=vehicle.device, signing_key=str(key))
        summary = run_bench(opts, **QUIET)
        assert "vehicle" not in summary  # no stand-in of the launcher's: the given device
        assert summary["mavlink"]["device"] == vehicle.device
        assert summary["mavlink"]["signing"]["good"] > 50 and summary["mavlink"]["signing"]["rejected"] == 0
    finally:
        vehicle.stop()


@pytest.mark.bench
def test_a_ground_station_beside_the_bench_sees_the_vehicle_and_reaches_it(tmp_path):
    """--ground-station: the vehicle's messages go on to a ground station (here a pymavlink link
    listening on loopback), and its PARAM_REQUEST_READ reaches the vehicle through the bridge."""
    from hil.bench.options import free_ports
    from servo_bridge.mavlink_link import connect, drain

    port = free_ports(1)[0]
    ground = connect(f"udpin:127.0.0.1:{port}", 255, 200)
    vehicle = StandIn("--params", parameter_file_for(tmp_path))
    servos, _ = make_servos(vehicle.device, tmp_path / "b")
    try:
        servos.forward_to(f"udpout:127.0.0.1:{port}")
        seen: list = []
        end = time.monotonic() + 5.0
        asked = False
        while time.monotonic() < end and not any(m.get_type() == "PARAM_VALUE" for m in seen):
            drive(servos, 0.05)
            seen += drain(ground)
            if not asked and any(m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1 for m in seen):
                ground.mav.param_request_read_send(1, 1, b"SCHED_LOOP_RATE", -1)
                asked = True
        kinds = {m.get_type() for m in seen if m.get_srcSystem() == 1}
        assert {"HEARTBEAT", "SERVO_OUTPUT_RAW", "PARAM_VALUE"} <= kinds
        value = next(m for m in seen if m.get_type() == "PARAM_VALUE")
        assert value.param_id == "SCHED_LOOP_RATE" and value.param_value == 50
        forwarded = servos.report()["ground_station"]
        assert forwarded["to_ground_station"] > 10 and forwarded["to_vehicle"] >= 1
    finally:
        servos.close()
        vehicle.stop()
        ground.close()


def test_no_fake_vehicle_needs_a_device(tmp_path):
    with pytest.raises(BenchError) as info:
        Bench(options(tmp_path, fake_vehicle=False))
    assert "--no-fake-vehicle needs --device URL" in str(info.value)


@pytest.mark.bench
def test_an_unsigned_bridge_on_a_signed_vehicle_is_told_why_nothing_answers(tmp_path):
    key = tmp_path / "key"
    key.write_text("parafoil bench key")
    vehicle = StandIn("--params", parameter_file_for(tmp_path), "--signing-key", str(key))
    try:
        with pytest.raises(VehicleError) as info:
            make_servos(vehicle.device, tmp_path / "b")
        message = str(info.value)
        assert "did not answer PARAM_REQUEST_READ" in message
        assert "signs its messages" in message and "--signing-key FILE" in message
    finally:
        vehicle.stop()


@pytest.mark.bench
def test_signing_with_a_wrong_key_is_refused_and_counted(tmp_path):
    keys = {"ours": tmp_path / "ours", "theirs": tmp_path / "theirs"}
    keys["ours"].write_text("parafoil bench key")
    keys["theirs"].write_text("somebody else's key")
    vehicle = StandIn("--params", parameter_file_for(tmp_path), "--signing-key", str(keys["theirs"]))
    try:
        with pytest.raises(VehicleError) as info:
            make_servos(vehicle.device, tmp_path / "b", signing_key=str(keys["ours"]), wait_s=2.0)
        assert "refused by signing" in str(info.value) and "badly signed" in str(info.value)
    finally:
        vehicle.stop()


# --- running -------------------------------------------------------------------------------------
@pytest.mark.bench
def test_manual_mode_from_the_vehicle_rc_input(tmp_path):
    """RC channel 6 high at 0.6 s switches to manual; the yaw stick (channel 4) at 1800 us is 60 %
    of the 2e5 N m full torque: the servos move to it, whatever the controller says."""
    args = ["--rc", "6=1900@0.6", "--rc", "4=1800@0.6"]
    summary = run_bench(options(tmp_path, mode="lockstep", duration=1.5, vehicle_args=args), **QUIET)
    assert "manual_mode" in [e["kind"] for e in summary["events"] if e["process"] == "bridge"]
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
def test_the_servo_model_on_the_simulated_clock_moves_only_when_told_the_time(tmp_path):
    """`hil fake-vehicle --servo-model lag --clock sim`: the measured position (SPOS9) follows the
    first-order lag (4 ms) step by step of the SYSTEM_TIME it is sent, while SERVO_OUTPUT_RAW is the
    command at once; nothing moves while no time is sent."""
    from servo_bridge.mavlink_link import mavlink

    vehicle = StandIn(
        "--param", "SERVO9_FUNCTION=1", "--param", "SCHED_LOOP_RATE=800", "--max-stream-hz", "1000",
        "--servo-model", "lag", "--clock", "sim",
    )  # fmt: skip
    try:
        client = Client(vehicle.device)
        assert client.interval(mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, 1000) == 0
        client.conn.mav.system_time_send(0, 0)
        assert client.ack(mavlink.MAV_CMD_DO_SET_SERVO, 9, 1600) == 0
        positions, echoes = [], []
        for k in range(1, 11):
            client.fresh()
            client.conn.mav.system_time_send(k * 1000, k)
            echoes.append(
                client.wait("SERVO_OUTPUT_RAW", 5, lambda m, k=k: m.time_usec == k * 1000).servo9_raw
            )
            positions.append(client.wait("NAMED_VALUE_FLOAT", 5, lambda m: m.name == "SPOS9").value)
        assert echoes == [1600] * 10
        assert np.allclose(positions, [1500 + 100 * (1 - 0.75**k) for k in range(1, 11)], atol=1e-3)
        time.sleep(0.3)
        client.pump()
        assert client.wait("SERVO_OUTPUT_RAW", 0.3) is None  # no time sent: nothing is reported
        client.close()
    finally:
        vehicle.stop()


# --- hil vehicle -----------------------------------------------------------------------------------
def test_hil_vehicle_params_is_the_file_a_ground_station_loads(tmp_path, capsys):
    from servo_bridge.mavlink_tool import main

    assert main(["params", "--vehicle", "standin"]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if not line.startswith("#")]
    assert lines[:5] == [
        "SERVO9_FUNCTION,1",
        "SERVO9_MIN,1100",
        "SERVO9_MAX,1900",
        "SERVO9_TRIM,1500",
        "SERVO9_REVERSED,0",
    ]
    assert len(lines) == 15


@pytest.mark.bench
def test_hil_vehicle_check_reports_each_parameter_and_the_granted_rates(tmp_path, capsys):
    from servo_bridge.mavlink_tool import main

    vehicle = StandIn("--params", parameter_file_for(tmp_path), "--param", "SERVO10_MAX=2000")
    try:
        assert main(["check", "--device", vehicle.device]) == 2
        out = capsys.readouterr().out
        assert re.search(r"SERVO10_MAX\s+file\s+1900\s+vehicle\s+2000\s+MISMATCH", out)
        assert re.search(r"SERVO9_FUNCTION\s+file\s+1\s+vehicle\s+1\s+ok", out)
        assert "stream SERVO_OUTPUT_RAW: asked 1 ms, granted 25 ms; DENIED from 1 ms" in out
        assert "-> 1 mismatch(es), 0 problem(s)" in out
    finally:
        vehicle.stop()


@pytest.mark.bench
def test_hil_vehicle_setup_signing_installs_the_key_over_channel_0(tmp_path):
    from servo_bridge.mavlink_link import mavlink
    from servo_bridge.mavlink_tool import main

    key = tmp_path / "key"
    key.write_text("parafoil bench key")
    vehicle = StandIn("--channel0")
    try:
        assert main(["setup-signing", "--device", vehicle.device, "--signing-key", str(key)]) == 0
        servos, _ = make_servos(vehicle.device, tmp_path / "b", signing_key=str(key), wait_s=3.0, probe=True)
        assert servos.link.signing()["good"] > 0 and servos.link.signing()["bad"] == 0
        servos.link.close()
    finally:
        vehicle.stop()
    vehicle = StandIn()  # not channel 0: the key is not taken
    try:
        assert (
            main(["setup-signing", "--device", vehicle.device, "--signing-key", str(key), "--wait-s", "1.5"])
            == 1
        )
        client = Client(vehicle.device)
        assert client.interval(mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, 25_000) == 0  # still unsigned
        client.close()
    finally:
        vehicle.stop()


# --- the vehicle-side watchdog (ArduPilot Lua) ---------------------------------------------------
LUA_STUBS = """
clock = 0
last_seen = 0
outputs = {}
texts = {}
millis = function() return clock end
gcs = {
  last_seen = function(self) return last_seen end,
  send_text = function(self, severity, text) table.insert(texts, text) end,
}
param = { get = function(self, name) if name == "SERVO10_TRIM" then return 1520 end return 1500 end }
SRV_Channels = {
  set_output_pwm_chan_timeout = function(self, chan, pwm, timeout_ms)
    outputs[chan] = {pwm = pwm, until_ms = clock + timeout_ms}
  end,
}
"""


def test_the_lua_watchdog_holds_trim_while_the_bridge_is_silent():
    """hil/vehicles/lua/hil_watchdog.lua under Lua 5.4 (lupa), with stand-ins of the four ArduPilot
    bindings it calls. Skipped without lupa: the script has not run on ArduPilot itself."""
    lupa = pytest.importorskip("lupa")
    from hil.config.loading import PACKAGE_DIR

    lua = lupa.LuaRuntime()
    lua.execute(LUA_STUBS)
    script = (PACKAGE_DIR / "vehicles" / "lua" / "hil_watchdog.lua").read_text()
    update, period = lua.execute(script)  # the script returns its first call and its period
    assert period == 50
    g = lua.globals()

    def step(ms: int, bridge_heard: bool) -> None:
        for _ in range(ms // 50):
            g.clock += 50
            if bridge_heard:
                g.last_seen = g.clock
            result = update()
            assert result[1] == 50  # it reschedules itself every 50 ms

    step(2000, False)  # never heard since boot: it does nothing
    assert len(list(g.outputs.keys())) == 0
    step(1000, True)
    step(950, False)  # silent for less than 1 s
    assert len(list(g.outputs.keys())) == 0
    step(100, False)  # silent past 1 s: outputs 9-11 (channels 8-10) held at their trims
    assert {k: g.outputs[k].pwm for k in g.outputs.keys()} == {8: 1500, 9: 1520, 10: 1500}
    assert g.outputs[8].until_ms == g.clock + 150  # refreshed while silent, lapses when it stops
    step(3000, False)
    assert g.outputs[8].until_ms == g.clock + 150
    assert list(g.texts.values()) == ["hil watchdog: bridge silent, servos to trim"]
    step(100, True)
    held_until = g.outputs[8].until_ms
    step(500, True)
    assert g.outputs[8].until_ms == held_until  # released: the bridge's commands rule again
    assert list(g.texts.values())[-1] == "hil watchdog: bridge back, servos released"
