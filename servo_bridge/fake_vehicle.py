"""`hil fake-vehicle`: a small MAVLink vehicle that behaves like an ArduPilot flight controller
for the servo bridge: the stand-in for a scaled vehicle's servos in tests and the demo.

It sends HEARTBEAT at 1 Hz, acknowledges commands, and refuses MAV_CMD_DO_SET_SERVO for a
servo whose function is not free, as ArduPilot does (SERVOx_FUNCTION not 0, 1, 22, 23, 51-66).
Its servo outputs follow DO_SET_SERVO or RC_CHANNELS_OVERRIDE with a servo's dynamics (a
first-order lag and a slew limit, from the vehicle file) and its limits. It streams
SERVO_OUTPUT_RAW and RC_CHANNELS at the intervals requested by MAV_CMD_SET_MESSAGE_INTERVAL.
Its RC receiver input can be scripted (``--rc CH=PWM[@T]``), and servo faults can be injected
(``--fault SERVO:stuck@T``, ``SERVO:scale=0.5@T``, ``SERVO:offset=50@T``).

Its clock (``--clock``): ``wall`` (default), seconds since it started, as a real vehicle's; or
``sim``, the simulated time of the last SYSTEM_TIME (``time_unix_usec``) the bridge sent after a
step's commands. With ``sim`` the servos move only when that clock advances, by exactly the
step; the streams and the times of ``--fault`` and ``--rc`` are in simulated time, so a lockstep
run gives the same servo lag however fast it runs. HEARTBEAT stays on the wall clock (it is the
link's liveness).
"""

from __future__ import annotations

import argparse
import json
import select
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from hil.config.vehicle import SET_SERVO_FUNCTIONS, load_vehicle
from hil.io.keys import read_key
from hil.realtime.options import FAKE_VEHICLE, add_options
from servo_bridge.mavlink_link import connect, drain, mavlink, signing_counts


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


class FakeVehicle:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.vehicle = load_vehicle(args.vehicle)
        key = read_key(args.signing_key) if args.signing_key else None
        info = self.vehicle.vehicle
        self.conn = connect(args.device, info.target_system, info.target_component, key=key)
        self.functions = {c.servo: c.function for c in self.vehicle.channels}
        trims = {c.servo: float(c.pwm_trim) for c in self.vehicle.channels}
        self.trims = trims
        self.limits = {c.servo: (c.pwm_min, c.pwm_max) for c in self.vehicle.channels}
        self.target = dict(trims)
        self.output = dict(trims)
        self.faults = [parse_fault(f) for f in args.fault]
        self.rc_script = sorted(parse_rc(r) for r in args.rc)
        self.rc = dict.fromkeys(range(1, 19), 1500)
        self.intervals = {}  # message id -> seconds
        self.last_sent: dict[int, float] = {}
        self.counts = {
            "do_set_servo": 0,
            "refused": 0,
            "rc_override": 0,
            "set_interval": 0,
            "servo_output_raw": 0,
        }
        self.start = time.monotonic()
        self.sim_clock = args.clock == "sim"
        self.sim_now = 0.0
        self.stop = False

    def wall(self) -> float:
        return time.monotonic() - self.start

    def now(self) -> float:
        """The servos' and the streams' clock: wall, or the simulated time (``--clock sim``)."""
        return self.sim_now if self.sim_clock else self.wall()

    def ack(self, command: int, result: int) -> None:
        self.conn.mav.command_ack_send(command, result)

    def handle(self, msg) -> None:
        kind = msg.get_type()
        if kind == "COMMAND_LONG":
            if msg.command == mavlink.MAV_CMD_DO_SET_SERVO:
                servo, pwm = int(msg.param1), float(msg.param2)
                function = self.functions.get(servo, 0)
                if function not in SET_SERVO_FUNCTIONS or servo not in self.target:
                    self.counts["refused"] += 1
                    self.ack(msg.command, mavlink.MAV_RESULT_DENIED)
                    return
                lo, hi = self.limits[servo]
                self.target[servo] = min(max(pwm, lo), hi)
                self.counts["do_set_servo"] += 1
                if msg.confirmation or self.args.ack_every:
                    self.ack(msg.command, mavlink.MAV_RESULT_ACCEPTED)
            elif msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                interval_us = msg.param2
                self.intervals[int(msg.param1)] = None if interval_us <= 0 else interval_us / 1e6
                self.counts["set_interval"] += 1
                self.ack(msg.command, mavlink.MAV_RESULT_ACCEPTED)
            else:
                self.ack(msg.command, mavlink.MAV_RESULT_UNSUPPORTED)
        elif kind == "SYSTEM_TIME" and self.sim_clock:
            t = msg.time_unix_usec / 1e6
            if t > self.sim_now:  # the bridge's step ended at t: run the servos to it, report them
                dt, self.sim_now = t - self.sim_now, t
                self.step_servos(dt)
                self.emit_streams(t)
        elif kind == "RC_CHANNELS_OVERRIDE":
            self.counts["rc_override"] += 1
            for servo in self.target:
                value = getattr(msg, f"chan{servo}_raw", 0)
                if value not in (0, 65535) and self.functions.get(servo) == 1:  # RCPassThru
                    lo, hi = self.limits[servo]
                    self.target[servo] = min(max(float(value), lo), hi)

    def step_servos(self, dt: float) -> None:
        """Servo dynamics toward the (faulted) target: first-order lag, slew limit, travel limits."""
        s = self.vehicle.servo
        t = self.now()
        for servo, target in self.target.items():
            out = self.output[servo]
            trim = self.trims[servo]
            stuck = False
            for f in self.faults:
                if f.servo == servo and t >= f.start_s:
                    if f.kind == "stuck":
                        stuck = True
                    elif f.kind == "scale":
                        target = trim + f.value * (target - trim)
                    else:
                        target = target + f.value
            if stuck:
                continue
            lo, hi = self.limits[servo]
            target = min(max(target, lo), hi)
            desired = out + (target - out) * (
                1.0 if s.time_constant_s <= 0 else min(1.0, dt / s.time_constant_s)
            )
            self.output[servo] = out + max(-s.slew_us_per_s * dt, min(s.slew_us_per_s * dt, desired - out))

    def reported(self, servo: int) -> int:
        """The servo's actual output (this stand-in has position feedback), faults included."""
        return int(round(self.output.get(servo, 0.0)))

    def emit(self, now: float) -> None:
        wall = self.wall()
        if wall - self.last_sent.get(0, -10.0) >= 1.0:
            self.conn.mav.heartbeat_send(
                mavlink.MAV_TYPE_PARAFOIL
                if hasattr(mavlink, "MAV_TYPE_PARAFOIL")
                else mavlink.MAV_TYPE_GENERIC,
                mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                0,
                0,
                mavlink.MAV_STATE_ACTIVE,
            )
            self.last_sent[0] = wall
        if not self.sim_clock:
            self.emit_streams(now)

    def emit_streams(self, now: float) -> None:
        """SERVO_OUTPUT_RAW and RC_CHANNELS, each at its requested interval of ``now``."""
        interval = self.intervals.get(mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW)
        if interval and now - self.last_sent.get(36, -10.0) >= interval - 1e-5:
            raw = [self.reported(i) for i in range(1, 17)]
            self.conn.mav.servo_output_raw_send(int(now * 1e6) & 0xFFFFFFFF, 0, *raw)
            self.counts["servo_output_raw"] += 1
            self.last_sent[36] = now
        interval = self.intervals.get(mavlink.MAVLINK_MSG_ID_RC_CHANNELS)
        if interval and now - self.last_sent.get(65, -10.0) >= interval - 1e-5:
            for start, ch, pwm in self.rc_script:
                if start <= now:
                    self.rc[ch] = pwm
            self.conn.mav.rc_channels_send(int(now * 1e3), 18, *[self.rc[i] for i in range(1, 19)], 255)
            self.last_sent[65] = now

    def run(self) -> int:
        print(f"READY fake-vehicle {self.args.device}", flush=True)
        last = self.now()
        end = self.args.duration or float("inf")
        while not self.stop and self.wall() < end:
            due = [self.last_sent.get(0, 0.0) + 1.0]
            if not self.sim_clock:
                due.append(self.last_sent.get(36, 0.0) + (self.intervals.get(36) or 1.0))
            wait = max(0.0, min(min(due) - self.wall(), 0.002))
            select.select([self.conn.port], [], [], wait)
            for msg in drain(self.conn):
                self.handle(msg)
            now = self.now()
            if not self.sim_clock:  # on the sim clock the servos move in handle(SYSTEM_TIME)
                self.step_servos(now - last)
            last = now
            self.emit(now)
        if self.args.report:
            Path(self.args.report).write_text(
                json.dumps({**self.counts, "signing": signing_counts(self.conn)})
            )
        return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_options(p, FAKE_VEHICLE)  # defined in hil.realtime.options, where `hil run` finds them too


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="hil fake-vehicle", description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        vehicle = FakeVehicle(args)
    except ValueError as exc:
        print(f"hil fake-vehicle: {exc}", file=sys.stderr)
        return 2

    def on_signal(signum, frame):
        vehicle.stop = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    return vehicle.run()


if __name__ == "__main__":
    sys.exit(main())
