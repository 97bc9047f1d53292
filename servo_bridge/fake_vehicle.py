"""`hil fake-vehicle`: a MAVLink stand-in for a stock ArduPilot flight controller (ArduPlane), on
the facts measured against ArduPlane 4.7-dev SITL (docs/mavlink.md, "The stand-in"):

- **Parameters.** Stock ArduPlane values (``SERVO1..4_FUNCTION`` = 4, 19, 70, 21, the rest 0;
  ``SERVOn_MIN/MAX/TRIM`` = 1100/1900/1500; ``SCHED_LOOP_RATE`` = 50; ``RC_OVERRIDE_TIME`` = 3 s;
  ``RCMAP_*`` = 1-4), changed by ``--vehicle-params`` (the vehicle file's), ``--params FILE``
  (a ground-station file, ``NAME,VALUE``) and ``--param NAME=VALUE``; read with
  PARAM_REQUEST_READ, set with PARAM_SET.
- **Every COMMAND_LONG is acknowledged.** MAV_CMD_DO_SET_SERVO on an output whose function is not
  0, 1, 22, 23, 28 or 51-66 is MAV_RESULT_FAILED with STATUSTEXT "ServoRelayEvent: Channel N is
  already in use". The pulse is not clamped to ``SERVOn_MIN/MAX``, and it holds for ever (until the
  pilot moves a pass-through input) whether or not the commander is still there.
- **Message intervals.** SET_MESSAGE_INTERVAL below what the main loop allows is DENIED with
  STATUSTEXT "Requested rate for message ID N too fast. Increase SCHED_LOOP_RATE". The shortest
  interval accepted is ``floor(1.25 / SCHED_LOOP_RATE)`` in whole ms: 25 ms at 50 Hz, 3 ms at 400,
  1 ms at 800 (the three figures measured). Streams go out from the main loop, no faster than
  ``--max-stream-hz`` (385 Hz, SITL's figure at loop 800).
- **Outputs** are computed each main-loop tick: RCPassThru (1) follows its own RC input, RCINn
  (51-66) RC input n, a DO_SET_SERVO pulse replaces either. SERVO_OUTPUT_RAW reports those outputs:
  an echo of the command, not a measurement (``port`` 0 carries outputs 1-16, port 1 17-32).
- **RC input.** SITL's defaults (1500 1500 1000 1500 1800 1000 1000 1800, 1500 above 8), scripted
  with ``--rc CH=PWM[@T]``. RC_CHANNELS_OVERRIDE replaces a channel for ``RC_OVERRIDE_TIME`` after
  the last override (0 disables overrides, -1 never times out); then the pilot's input rules.
  Channels 1-8: 0 releases, 65535 leaves alone; 9-18: 0 and 65535 leave alone, 65534 releases.
- **Signing.** With a key, unsigned messages are dropped without an answer, except with
  ``--channel0`` (the USB link, where ArduPilot accepts them). SETUP_SIGNING installs a key, on
  channel 0 only.
- **Servo model** (``--servo-model lag``, off by default, a stand-in option with no ArduPilot
  counterpart): a servo with a first-order lag and a slew limit (the vehicle file's ``[servo]``)
  and the ``--fault`` faults, reported as a measured position (NAMED_VALUE_FLOAT ``SPOSn``, us)
  beside SERVO_OUTPUT_RAW, which stays the echo.

Its clock (``--clock``): ``wall`` (default), seconds since it started; or ``sim``, the simulated
time of the last SYSTEM_TIME (``time_unix_usec``) the bridge sent: the main loop then ticks on each
SYSTEM_TIME, and the streams, ``--rc``, ``--fault`` and the override timeout are in simulated time.
HEARTBEAT stays on the wall clock (it is the link's liveness).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from hil.config.vehicle import RCIN_FIRST, SET_SERVO_FUNCTIONS, expected_parameters, load_vehicle
from hil.io.keys import read_key
from hil.realtime.options import FAKE_VEHICLE, add_options
from servo_bridge.mavlink_link import connect, drain, mavlink, readable, signing_counts

SITL_RC = {1: 1500, 2: 1500, 3: 1000, 4: 1500, 5: 1800, 6: 1000, 7: 1000, 8: 1800}
"""ArduPilot SITL's RC inputs at start (channels above 8: 1500)."""
ARDUPLANE_FUNCTIONS = {1: 4, 2: 19, 3: 70, 4: 21}  # aileron, elevator, throttle, rudder
MAX_OUTPUTS = 32
SMALL_RC_CHANGE_US = 10  # a DO_SET_SERVO pulse on a pass-through output holds until the input moves more
UINT16_MAX = 65535


def stock_parameters() -> dict[str, float]:
    """The stock ArduPlane parameters the stand-in models."""
    p: dict[str, float] = {
        "SCHED_LOOP_RATE": 50,
        "RC_OVERRIDE_TIME": 3,
        "RCMAP_ROLL": 1,
        "RCMAP_PITCH": 2,
        "RCMAP_THROTTLE": 3,
        "RCMAP_YAW": 4,
        "SYSID_THISMAV": 1,
        "SYSID_MYGCS": 255,
    }
    for n in range(1, 17):
        p[f"SERVO{n}_FUNCTION"] = ARDUPLANE_FUNCTIONS.get(n, 0)
        p[f"SERVO{n}_MIN"], p[f"SERVO{n}_MAX"], p[f"SERVO{n}_TRIM"] = 1100, 1900, 1500
        p[f"SERVO{n}_REVERSED"] = 0
    return {k: float(v) for k, v in p.items()}


def shortest_interval_ms(loop_rate_hz: float) -> int:
    """The shortest SET_MESSAGE_INTERVAL (whole ms) a main loop of ``loop_rate_hz`` accepts."""
    return max(1, math.floor(1250.0 / loop_rate_hz))


@dataclass
class Fault:
    servo: int
    kind: str  # stuck | scale | offset
    value: float
    start_s: float


def parse_fault(text: str) -> Fault:
    """``SERVO:stuck[@T]``, ``SERVO:scale=X[@T]`` or ``SERVO:offset=US[@T]``."""
    try:
        servo, rest = text.split(":", 1)
        what, _, start = rest.partition("@")
        kind, _, value = what.partition("=")
        if kind not in ("stuck", "scale", "offset") or (kind != "stuck" and not value):
            raise ValueError
        return Fault(int(servo), kind, float(value or 0.0), float(start or 0.0))
    except ValueError:
        raise ValueError(
            f"--fault {text!r}: expected SERVO:stuck[@T], SERVO:scale=X[@T] or SERVO:offset=US[@T]"
        ) from None


def parse_rc(text: str) -> tuple[float, int, int]:
    """``CH=PWM[@T]`` -> (T, channel, pwm)."""
    try:
        what, _, start = text.partition("@")
        ch, pwm = what.split("=")
        return float(start or 0.0), int(ch), int(pwm)
    except ValueError:
        raise ValueError(f"--rc {text!r}: expected CH=PWM[@T]") from None


def parse_parameters(text: str, where: str) -> dict[str, float]:
    """``NAME,VALUE`` or ``NAME VALUE`` lines (``#`` comments), or ``NAME=VALUE``."""
    out = {}
    for number, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.replace(",", " ").replace("=", " ").split()
        try:
            if len(parts) != 2:
                raise ValueError
            out[parts[0].upper()] = float(parts[1])
        except ValueError:
            raise ValueError(f"{where}, line {number}: expected NAME,VALUE, got {line!r}") from None
    return out


class FakeVehicle:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.vehicle = load_vehicle(args.vehicle)  # only its [servo] table: the servo model
        self.params = stock_parameters()
        if args.vehicle_params:  # what a user loads in a ground station (hil vehicle params)
            self.params.update(expected_parameters(self.vehicle))
        if args.params:
            self.params.update(parse_parameters(Path(args.params).read_text(), args.params))
        for text in args.param:
            self.params.update(parse_parameters(text, f"--param {text!r}"))
        self.key = read_key(args.signing_key) if args.signing_key else None
        self.system = int(self.params["SYSID_THISMAV"])
        self.conn = connect(args.device, self.system, 1, key=self.key, allow_unsigned=args.channel0)
        self.faults = [parse_fault(f) for f in args.fault]
        self.rc_script = sorted(parse_rc(r) for r in args.rc)
        self.pilot = {ch: SITL_RC.get(ch, 1500) for ch in range(1, 19)}
        self.overrides: dict[int, tuple[int, float]] = {}  # channel -> (pwm, time of the override)
        self.held: dict[int, tuple[float, int]] = {}  # DO_SET_SERVO: servo -> (pwm, its input then)
        self.outputs = {n: 0.0 for n in range(1, MAX_OUTPUTS + 1)}
        self.positions: dict[int, float] = {}  # the servo model's positions (--servo-model lag)
        self.intervals: dict[int, float] = {}  # message id -> seconds
        self.next_due: dict[int, float] = {}
        self.counts = dict.fromkeys(
            (
                "do_set_servo",
                "do_set_servo_failed",
                "rc_override",
                "set_interval",
                "set_interval_denied",
                "servo_output_raw",
                "param_read",
                "statustext",
                "setup_signing",
            ),
            0,
        )
        self.start = time.monotonic()
        self.sim_clock = args.clock == "sim"
        self.sim_now = 0.0
        self.last_tick = 0.0
        self.last_heartbeat = -10.0
        self.stop = False
        self.text_id = 0
        self.tick(0.0)

    # --- clocks and parameters ------------------------------------------------------------
    def wall(self) -> float:
        return time.monotonic() - self.start

    def now(self) -> float:
        """The main loop's clock: wall, or the simulated time (``--clock sim``)."""
        return self.sim_now if self.sim_clock else self.wall()

    def param(self, name: str, default: float = 0.0) -> float:
        return self.params.get(name, default)

    def function(self, servo: int) -> int:
        return int(self.param(f"SERVO{servo}_FUNCTION"))

    @property
    def loop_rate_hz(self) -> float:
        return max(1.0, self.param("SCHED_LOOP_RATE", 50.0))

    def statustext(self, text: str) -> None:
        """STATUSTEXT; a text over 50 characters in chunks of one ``id`` (MAVLink 2, as ArduPilot)."""
        chunks = [text[i : i + 50] for i in range(0, len(text), 50)]
        self.text_id = self.text_id % 65535 + 1 if len(chunks) > 1 else 0
        for seq, chunk in enumerate(chunks):
            self.conn.mav.statustext_send(mavlink.MAV_SEVERITY_INFO, chunk.encode(), self.text_id, seq)
        self.counts["statustext"] += 1

    # --- RC input and outputs ---------------------------------------------------------------
    def rc_in(self, channel: int) -> int:
        """RC input ``channel``: the override while it lasts, else the pilot's."""
        timeout = self.param("RC_OVERRIDE_TIME", 3.0)
        if channel in self.overrides and timeout != 0:
            pwm, when = self.overrides[channel]
            if timeout < 0 or self.now() - when < timeout:
                return pwm
        return self.pilot[channel]

    def passthrough_input(self, servo: int) -> int | None:
        f = self.function(servo)
        if f == 1 and servo <= 16:
            return servo
        if RCIN_FIRST <= f < RCIN_FIRST + 16:
            return f - RCIN_FIRST + 1
        return None

    def output_of(self, servo: int) -> float:
        f, rc = self.function(servo), self.passthrough_input(servo)
        if servo in self.held:
            pwm, then = self.held[servo]
            if rc is None or abs(self.rc_in(rc) - then) <= SMALL_RC_CHANGE_US:
                return pwm
            del self.held[servo]  # the pilot moved the input: pass-through again
        if rc is not None:
            return float(self.rc_in(rc))
        if f == 0 or f in SET_SERVO_FUNCTIONS:
            return self.outputs[servo]  # unassigned: whatever it last held (0 at start)
        if f == 70:  # throttle, disarmed
            return self.param(f"SERVO{servo}_MIN", 1100)
        return self.param(f"SERVO{servo}_TRIM", 1500)

    def tick(self, dt: float) -> None:
        """One main-loop tick: scripted RC, outputs, the servo model."""
        t = self.now()
        for start, ch, pwm in self.rc_script:
            if start <= t:
                self.pilot[ch] = pwm
        for servo in self.outputs:
            self.outputs[servo] = self.output_of(servo)
        if self.args.servo_model == "lag":
            self.step_model(dt)

    def step_model(self, dt: float) -> None:
        """The servo model: first-order lag and slew limit toward the output, with the faults."""
        s = self.vehicle.servo
        t = self.now()
        for servo, target in self.outputs.items():
            if not target:
                continue
            out = self.positions.setdefault(servo, target)
            trim = self.param(f"SERVO{servo}_TRIM", 1500)
            stuck = False
            for f in self.faults:
                if f.servo == servo and t >= f.start_s:
                    stuck = stuck or f.kind == "stuck"
                    if f.kind == "scale":
                        target = trim + f.value * (target - trim)
                    elif f.kind == "offset":
                        target += f.value
            if stuck:
                continue
            alpha = 1.0 if s.time_constant_s <= 0 else min(1.0, dt / s.time_constant_s)
            step = (target - out) * alpha
            limit = s.slew_us_per_s * dt
            self.positions[servo] = out + max(-limit, min(limit, step))

    # --- messages ---------------------------------------------------------------------------
    def ack(self, msg, result: int) -> None:
        """COMMAND_ACK addressed to the commander, as ArduPilot's GCS_MAVLINK::handle_command_long
        sends it: progress 0, result_param2 0, target = the command's sender (system, component)."""
        self.conn.mav.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def do_set_servo(self, msg) -> int:
        servo, pwm = int(msg.param1), float(msg.param2)
        if not 1 <= servo <= MAX_OUTPUTS:
            return mavlink.MAV_RESULT_FAILED
        if self.function(servo) not in SET_SERVO_FUNCTIONS:
            self.counts["do_set_servo_failed"] += 1
            self.statustext(f"ServoRelayEvent: Channel {servo} is already in use")
            return mavlink.MAV_RESULT_FAILED
        rc = self.passthrough_input(servo)
        self.held[servo] = (pwm, self.rc_in(rc) if rc is not None else 0)  # no clamp to MIN/MAX
        self.counts["do_set_servo"] += 1
        return mavlink.MAV_RESULT_ACCEPTED

    def set_interval(self, msg) -> int:
        msg_id, interval_us = int(msg.param1), float(msg.param2)
        self.counts["set_interval"] += 1
        if interval_us < -1:
            return mavlink.MAV_RESULT_DENIED
        if interval_us <= 0:  # -1: stop; 0: the default rate, which these streams do not have
            self.intervals.pop(msg_id, None)
            return mavlink.MAV_RESULT_ACCEPTED
        interval_ms = int(interval_us // 1000)
        if interval_ms < shortest_interval_ms(self.loop_rate_hz):
            self.counts["set_interval_denied"] += 1
            self.statustext(f"Requested rate for message ID {msg_id} too fast. Increase SCHED_LOOP_RATE")
            return mavlink.MAV_RESULT_DENIED
        self.intervals[msg_id] = interval_ms / 1e3
        self.next_due[msg_id] = self.now()
        return mavlink.MAV_RESULT_ACCEPTED

    def command(self, msg) -> None:
        if msg.command == mavlink.MAV_CMD_DO_SET_SERVO:
            result = self.do_set_servo(msg)
        elif msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self.set_interval(msg)
        else:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        self.ack(msg, result)  # every command is acknowledged, as ArduPilot does

    def rc_override(self, msg) -> None:
        self.counts["rc_override"] += 1
        now = self.now()
        for ch in range(1, 19):
            value = getattr(msg, f"chan{ch}_raw", 0)
            release = value == 0 if ch <= 8 else value == UINT16_MAX - 1
            ignore = value == UINT16_MAX if ch <= 8 else value in (0, UINT16_MAX)
            if release:
                self.overrides.pop(ch, None)
            elif not ignore:
                self.overrides[ch] = (int(value), now)

    def send_param(self, name: str) -> None:
        names = list(self.params)
        self.conn.mav.param_value_send(
            name.encode(), self.params[name], mavlink.MAV_PARAM_TYPE_REAL32, len(names), names.index(name)
        )

    def setup_signing(self, msg) -> None:
        if not self.args.channel0:  # ArduPilot installs a key from a private link (USB) only
            return
        self.counts["setup_signing"] += 1
        key = bytes(msg.secret_key)
        if not any(key):
            self.key = None
            self.conn.mav.signing.sign_outgoing = False
            return
        self.key = key
        self.conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=lambda mav, msg_id: True)

    def handle(self, msg) -> None:
        kind = msg.get_type()
        if kind == "COMMAND_LONG":
            self.command(msg)
        elif kind == "RC_CHANNELS_OVERRIDE" and msg.target_system == self.system:
            self.rc_override(msg)
        elif kind == "PARAM_REQUEST_READ":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            self.counts["param_read"] += 1
            if name.upper() in self.params:  # an unknown name: no answer, as ArduPilot
                self.send_param(name.upper())
        elif kind == "PARAM_SET":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            self.params[name.upper()] = float(msg.param_value)
            self.send_param(name.upper())
        elif kind == "SETUP_SIGNING":
            self.setup_signing(msg)
        elif kind == "SYSTEM_TIME" and self.sim_clock:
            t = msg.time_unix_usec / 1e6
            if t >= self.sim_now:  # the bridge's step ended at t: one main-loop tick there
                dt, self.sim_now = t - self.sim_now, t
                self.tick(dt)
                self.emit_streams(t)
            # the tick is done (after its streams): the lockstep handshake of the simulated clock
            self.conn.mav.system_time_send(msg.time_unix_usec, msg.time_boot_ms)

    # --- streams ----------------------------------------------------------------------------
    def due(self, msg_id: int, now: float) -> bool:
        """Whether a stream is due at ``now``; its schedule advances by its interval (no drift)."""
        interval = self.intervals.get(msg_id)
        if not interval:
            return False
        interval = max(interval, 1.0 / self.args.max_stream_hz)
        due = self.next_due.get(msg_id, now)
        if now + 1e-6 < due:
            return False
        self.next_due[msg_id] = due + interval if now - due < interval else now + interval
        return True

    def emit_streams(self, now: float) -> None:
        if self.due(mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, now):
            usec = int(now * 1e6) & 0xFFFFFFFF
            wide = any(self.function(n) or self.outputs[n] for n in range(17, MAX_OUTPUTS + 1))
            for port in (0, 1) if wide else (0,):
                raw = [int(round(self.outputs[port * 16 + i])) for i in range(1, 17)]
                self.conn.mav.servo_output_raw_send(usec, port, *raw)
            self.counts["servo_output_raw"] += 1
            for servo, position in self.positions.items():
                self.conn.mav.named_value_float_send(int(now * 1e3), f"SPOS{servo}".encode(), position)
        if self.due(mavlink.MAVLINK_MSG_ID_RC_CHANNELS, now):
            rc = [self.rc_in(ch) for ch in range(1, 19)]
            self.conn.mav.rc_channels_send(int(now * 1e3) & 0xFFFFFFFF, 16, *rc, 255)

    def heartbeat(self) -> None:
        wall = self.wall()
        if wall - self.last_heartbeat >= 1.0:
            self.conn.mav.heartbeat_send(
                mavlink.MAV_TYPE_FIXED_WING,
                mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                0,
                0,
                mavlink.MAV_STATE_STANDBY,
            )
            self.last_heartbeat = wall

    def run(self) -> int:
        import select

        print(f"READY fake-vehicle {self.args.device}", flush=True)
        end = self.args.duration or float("inf")
        period = 1.0 / self.loop_rate_hz
        next_tick = self.wall()
        while not self.stop and self.wall() < end:
            self.heartbeat()
            wait = min(self.last_heartbeat + 1.0, next_tick if not self.sim_clock else end) - self.wall()
            select.select([readable(self.conn)], [], [], max(0.0, min(wait, 0.05)))
            for msg in drain(self.conn):
                self.handle(msg)
            if not self.sim_clock and self.wall() >= next_tick:
                now = self.now()
                self.tick(now - self.last_tick)
                self.last_tick = now
                self.emit_streams(now)
                period = 1.0 / self.loop_rate_hz
                next_tick = next_tick + period if self.wall() - next_tick < period else self.wall() + period
        if self.args.report:
            report = {
                **self.counts,
                "signing": signing_counts(self.conn),
                "outputs": {str(n): v for n, v in self.outputs.items() if v},
                "changed_from_stock": {
                    k: v for k, v in self.params.items() if stock_parameters().get(k) != v
                },
            }
            Path(self.args.report).write_text(json.dumps(report))
        return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_options(p, FAKE_VEHICLE)  # defined in hil.realtime.options, where `hil run` finds them too


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="hil fake-vehicle", description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        vehicle = FakeVehicle(args)
    except (ValueError, OSError) as exc:
        print(f"hil fake-vehicle: {exc}", file=sys.stderr)
        return 2

    def on_signal(signum, frame):
        vehicle.stop = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    return vehicle.run()


if __name__ == "__main__":
    sys.exit(main())
