"""The stand-in (`hil fake-vehicle`) answers as real ArduPilot was measured to (ArduPlane 4.7-dev
SITL; docs/mavlink.md): one test per fact, over real MAVLink 2 bytes on loopback. Each fails if the
stand-in answers differently."""

from __future__ import annotations

import time

import pytest

from hil.io.keys import read_key
from servo_bridge.mavlink_link import is_signed, mavlink
from servo_bridge.mavlink_testing import Client, StandIn

pytestmark = pytest.mark.bench
SERVO_OUTPUT_RAW, RC_CHANNELS = mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, mavlink.MAVLINK_MSG_ID_RC_CHANNELS
DO_SET_SERVO, SET_INTERVAL = mavlink.MAV_CMD_DO_SET_SERVO, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL


@pytest.fixture(scope="module")
def stock():
    """A stock ArduPlane plus SERVO9..11_FUNCTION = 1, SERVO12_FUNCTION = 59 (RCIN9) and the pilot's
    RC input 10 at 1600 (to tell the pilot's input from trim)."""
    params = ["SERVO9_FUNCTION=1", "SERVO10_FUNCTION=1", "SERVO11_FUNCTION=1", "SERVO12_FUNCTION=59"]
    vehicle = StandIn(*[w for p in params for w in ("--param", p)], "--rc", "10=1600")
    client = Client(vehicle.device)
    assert client.interval(SERVO_OUTPUT_RAW, 25_000) == mavlink.MAV_RESULT_ACCEPTED
    assert client.interval(RC_CHANNELS, 50_000) == mavlink.MAV_RESULT_ACCEPTED
    yield client
    client.close()
    vehicle.stop()


def test_stock_arduplane_parameters(stock):
    want = {
        "SERVO1_FUNCTION": 4,
        "SERVO2_FUNCTION": 19,
        "SERVO3_FUNCTION": 70,
        "SERVO4_FUNCTION": 21,
        "SERVO5_FUNCTION": 0,
        "SERVO9_FUNCTION": 1,  # the one change, from --param
        "SERVO9_MIN": 1100,
        "SERVO9_MAX": 1900,
        "SERVO9_TRIM": 1500,
        "SERVO9_REVERSED": 0,
        "SCHED_LOOP_RATE": 50,
        "RC_OVERRIDE_TIME": 3,
        "RCMAP_ROLL": 1,
        "RCMAP_YAW": 4,
    }
    assert {name: stock.param(name) for name in want} == want
    assert stock.param("NO_SUCH_PARAM") is None  # no answer, as ArduPilot


def test_sitl_rc_defaults(stock):
    msg = stock.wait("RC_CHANNELS", 2.0)
    assert [getattr(msg, f"chan{i}_raw") for i in range(1, 9)] == [
        1500,
        1500,
        1000,
        1500,
        1800,
        1000,
        1000,
        1800,
    ]


def test_do_set_servo_on_an_assigned_output_fails_with_already_in_use(stock):
    assert stock.ack(DO_SET_SERVO, 1, 1600) == mavlink.MAV_RESULT_FAILED  # SERVO1_FUNCTION = 4
    stock.wait("STATUSTEXT", 1.0)
    assert "ServoRelayEvent: Channel 1 is already in use" in stock.texts()


def test_every_do_set_servo_is_acknowledged_and_not_clamped(stock):
    acks = 0
    for batch in range(15):  # 300 unconfirmed commands, in bursts of 20 (a loopback socket's buffer
        stock.fresh()  # holds about 270 datagrams: a busy host must not lose them before the stand-in reads)
        for k in range(20):
            stock.command(DO_SET_SERVO, 9, 1400 + batch * 20 + k)
        end = time.monotonic() + 2.0
        while time.monotonic() < end and len(_acks(stock)) < 20:
            stock.pump()
            time.sleep(0.002)
        assert all(m.result == mavlink.MAV_RESULT_ACCEPTED for m in _acks(stock))
        acks += len(_acks(stock))
    assert acks == 300
    for pwm in (2100, 900):  # limits 1100/1900: ArduPilot passes the pulse through
        assert stock.ack(DO_SET_SERVO, 9, pwm) == mavlink.MAV_RESULT_ACCEPTED
        time.sleep(0.1)
        assert stock.output(9) == pwm


def _acks(client) -> list:
    return [m for m in client.seen if m.get_type() == "COMMAND_ACK" and m.command == DO_SET_SERVO]


def test_a_do_set_servo_pulse_holds_after_the_commander_goes_silent(stock):
    assert stock.ack(DO_SET_SERVO, 11, 1720) == mavlink.MAV_RESULT_ACCEPTED
    time.sleep(4.0)  # past RC_OVERRIDE_TIME, with no heartbeat or command from us
    assert stock.output(11) == 1720


def test_the_output_is_an_echo_of_the_command(stock):
    """SERVO_OUTPUT_RAW is the pulse written, exactly and at the next loop tick: no servo lag."""
    assert stock.ack(DO_SET_SERVO, 9, 1234) == mavlink.MAV_RESULT_ACCEPTED
    time.sleep(0.06)  # two main-loop ticks at 50 Hz
    assert stock.output(9) == 1234
    assert stock.wait("NAMED_VALUE_FLOAT", 0.3) is None  # no position report without the servo model


def test_rc_override_holds_for_rc_override_time_then_the_pilot_rules(stock):
    stock.set_param("RC_OVERRIDE_TIME", 1.0)  # shortened for the test (stock: 3 s, read above)
    try:
        stock.override(ch10=1750, ch9=1300)
        time.sleep(0.1)
        assert stock.output(10) == 1750 and stock.output(12) == 1300  # 12 is RCIN9: it follows RC 9
        time.sleep(0.5)
        assert stock.output(10) == 1750
        time.sleep(0.7)  # 1.3 s after the last override
        assert stock.output(10) == 1600 and stock.output(12) == 1500  # the pilot's inputs
    finally:
        stock.set_param("RC_OVERRIDE_TIME", 3.0)


def test_rc_override_leaves_alone_and_releases_as_mavlink_says(stock):
    stock.override(ch6=1900)
    time.sleep(0.15)
    assert stock.wait("RC_CHANNELS", 1.0, lambda m: m.chan6_raw == 1900) is not None
    stock.override()  # 65535 on 1-8: leave alone
    time.sleep(0.15)
    assert stock.wait("RC_CHANNELS", 1.0).chan6_raw == 1900
    chans = [65535] * 8 + [0] * 10
    chans[5] = 0  # 0 on 1-8: release
    stock.conn.mav.rc_channels_override_send(1, 1, *chans)
    time.sleep(0.15)
    assert stock.wait("RC_CHANNELS", 1.0, lambda m: m.chan6_raw == 1000) is not None


def test_intervals_below_the_default_loop_are_denied(stock):
    assert stock.interval(SERVO_OUTPUT_RAW, 24_999) == mavlink.MAV_RESULT_DENIED  # 24 ms: too fast
    stock.wait("STATUSTEXT", 1.0)
    assert "Requested rate for message ID 36 too fast. Increase SCHED_LOOP_RATE" in stock.texts()
    assert stock.interval(SERVO_OUTPUT_RAW, 25_000) == mavlink.MAV_RESULT_ACCEPTED


@pytest.mark.parametrize(
    ("loop", "denied_us", "accepted_us", "rate_hz"),
    [(50, 24_000, 25_000, 40), (400, 2_999, 3_000, 333), (400, 2_999, 4_000, 250), (800, 999, 1_000, 385)],
)
def test_the_loop_rate_sets_the_shortest_interval_and_the_rates_are_as_measured(
    loop, denied_us, accepted_us, rate_hz
):
    """DENIED below what SCHED_LOOP_RATE allows; the rates SITL gave (40, 333, 250, about 385 Hz).
    Counted on the stand-in's simulated clock (one main-loop tick per 1 ms SYSTEM_TIME), so that a
    busy host cannot change the figure."""
    vehicle = StandIn("--param", f"SCHED_LOOP_RATE={loop}", "--clock", "sim")
    try:
        client = Client(vehicle.device)
        assert client.interval(SERVO_OUTPUT_RAW, denied_us) == mavlink.MAV_RESULT_DENIED
        assert client.interval(SERVO_OUTPUT_RAW, accepted_us) == mavlink.MAV_RESULT_ACCEPTED
        client.fresh()
        for ms in range(1, 1001):  # one simulated second
            client.conn.mav.system_time_send(ms * 1000, ms)
            if ms % 20 == 0:  # a round trip: the stand-in has read all before (no socket overflow)
                assert client.param("SCHED_LOOP_RATE") == loop
        client.collect("SERVO_OUTPUT_RAW", 0.2)
        times = [m.time_usec for m in client.seen if m.get_type() == "SERVO_OUTPUT_RAW" and m.time_usec > 0]
        assert abs(len(times) - rate_hz) <= 1, len(times)
        client.close()
    finally:
        vehicle.stop()


def test_outputs_above_16_are_reported_on_port_1():
    vehicle = StandIn("--param", "SERVO17_FUNCTION=1")
    try:
        client = Client(vehicle.device)
        assert client.interval(SERVO_OUTPUT_RAW, 25_000) == mavlink.MAV_RESULT_ACCEPTED
        assert client.ack(DO_SET_SERVO, 17, 1234) == mavlink.MAV_RESULT_ACCEPTED
        time.sleep(0.1)
        assert client.output(17) == 1234 and client.output(1) == 1500
        client.close()
    finally:
        vehicle.stop()


def test_signing_drops_unsigned_messages_except_on_channel_0(tmp_path):
    key_file = tmp_path / "key"
    key_file.write_text("parafoil bench key")
    for channel0, answered in ((False, False), (True, True)):
        vehicle = StandIn("--signing-key", str(key_file), *(["--channel0"] if channel0 else []))
        try:
            client = Client(vehicle.device)  # unsigned: it still hears the (signed) heartbeats
            result = client.ack(SET_INTERVAL, SERVO_OUTPUT_RAW, 25_000, timeout_s=1.0)
            assert (result is not None) == answered  # dropped silently: no answer at all
            assert is_signed(client.wait("HEARTBEAT", 2.0))
            client.close()
        finally:
            vehicle.stop()


def test_setup_signing_installs_a_key_on_channel_0_only(tmp_path):
    key_file = tmp_path / "key"
    key_file.write_text("parafoil bench key")
    key = read_key(key_file)
    for channel0 in (False, True):
        vehicle = StandIn(*(["--channel0"] if channel0 else []))
        try:
            client = Client(vehicle.device)
            client.conn.mav.setup_signing_send(1, 1, key, 0)
            time.sleep(0.3)
            client.fresh()
            heartbeat = client.wait("HEARTBEAT", 2.5)
            assert is_signed(heartbeat) == channel0
            client.close()
            if channel0:  # signed with the installed key: a client with it accepts them
                signed = Client(vehicle.device, key=key)
                assert signed.wait("HEARTBEAT", 2.5) is not None
                assert signed.conn.mav.signing.goodsig_count > 0
                signed.close()
        finally:
            vehicle.stop()


def test_the_ack_is_addressed_to_the_commander(stock):
    """ArduPilot acknowledges with target_system and target_component set to the command's sender
    (GCS_MAVLINK::handle_command_long); the client here is system 255, component 190."""
    stock.fresh()
    assert stock.ack(DO_SET_SERVO, 9, 1500) == mavlink.MAV_RESULT_ACCEPTED
    ack = _acks(stock)[-1]
    assert (ack.target_system, ack.target_component) == (255, 190)
    assert (ack.progress, ack.result_param2) == (0, 0)
