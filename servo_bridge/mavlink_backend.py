"""The servo bridge's ``mavlink`` backend: a scaled vehicle's servos through its flight controller
(ArduPilot; docs/mavlink.md).

- **Start-up, as a stock vehicle allows.**
  1. HEARTBEAT from the configured system and component (nothing else counts as the vehicle).
  2. The vehicle file checked against the vehicle: ``SERVOn_FUNCTION``, ``MIN``, ``MAX``, ``TRIM``,
     ``REVERSED`` read with PARAM_REQUEST_READ; a mismatch is an error naming the parameter.
  3. SERVO_OUTPUT_RAW requested at the control rate, RC_CHANNELS at the file's interval
     (MAV_CMD_SET_MESSAGE_INTERVAL). A DENIED request (ArduPilot: faster than ``SCHED_LOOP_RATE``
     allows) falls back, 1 ms at a time, to the fastest interval the vehicle accepts; the rate
     achieved and the vehicle's STATUSTEXT are logged and reported.
  4. The pilot's RC input read: a manual-mode switch that is on is an error before the run.
  5. Every channel to trim.
- **Two rates.** The plant and the controller keep their rate. The bridge commands and reads the
  vehicle at the vehicle's rate: every ``k`` control steps, ``k h`` >= the granted interval; in
  between, the last feedback holds.
- **Commands** (the vehicle file's ``command``): ``rc_override`` (default) overrides, for each
  axis, the RC input its output passes through (RCPassThru: the output's own number; RCINn: n), and
  leaves every other channel alone; a flight input (``RCMAP_*``) is refused unless the file allows
  it. When the bridge stops, ArduPilot returns to the pilot's input after ``RC_OVERRIDE_TIME``.
  ``do_set_servo`` sends MAV_CMD_DO_SET_SERVO per channel; its output holds for ever.
  Every pulse is clamped to the file's limits here (ArduPilot clamps neither).
- **Feedback** (``feedback``): ``output_echo`` (default), SERVO_OUTPUT_RAW, the pulse the flight
  controller writes: an echo of the command, not a measurement (its delay is measured and
  reported); or ``servo_position``, a measured position the vehicle reports (NAMED_VALUE_FLOAT
  ``SPOSn``, us). SERVO_OUTPUT_RAW's ``port`` is honoured (port 1: outputs 17-32). The feedback,
  mapped back to torque, then the scenario's scheduled fault (6), is the delivered torque.
- **Failsafe and reconnection.** A lost socket (TCP EOF or reset, a serial device gone), no
  HEARTBEAT for ``heartbeat_timeout_s`` or no feedback for ``feedback_timeout_ms`` (at least three
  granted intervals): servos to trim,
  delivered torque zero, ``vehicle_link_lost``. The link reopens by itself; at the vehicle's next
  HEARTBEAT, if no feedback came back by itself, the streams and trims are requested again; the
  first feedback ends the failsafe (``vehicle_link_recovered``, with the time since that heartbeat).
- **Exit.** Trim is commanded on every exit path the process lives through (end of run, an
  error, SIGTERM, SIGINT). After kill -9 only the vehicle can act: hence ``rc_override`` by
  default, or the Lua watchdog (hil/vehicles/lua/hil_watchdog.lua).
- **Simulated clock** (``sim_clock``, lockstep with ``hil fake-vehicle --clock sim``): after a
  vehicle step's commands, SYSTEM_TIME with ``time_unix_usec`` = the simulated time at the end of
  the step. Never sent to a real vehicle: ArduPilot would take it as the date.
"""

from __future__ import annotations

import atexit
import math
import signal
import time
from collections import deque

import numpy as np

from hil import AXES
from hil.config.vehicle import Vehicle, expected_parameters
from hil.io.keys import read_key
from hil.realtime.options import HOST, MAVLINK_PORT
from servo_bridge.mavlink_link import PYMAVLINK_SAID, VehicleLink, is_signed, mavlink

# sim clock: how long a step waits for its feedback before the link counts as lost
SIM_CLOCK_FEEDBACK_WAIT_S = 0.5
FEEDBACK_INTERVALS = 3  # the feedback timeout spans at least this many granted intervals
HEARTBEAT_PERIOD_S = 0.2  # 5 Hz: the vehicle-side watchdog (hil_watchdog.lua) times out after 1 s
LONGEST_INTERVAL_MS = 200  # the slowest stream interval tried before giving up
FLIGHT_INPUTS = ("RCMAP_ROLL", "RCMAP_PITCH", "RCMAP_THROTTLE", "RCMAP_YAW")
UINT16_MAX = 65535
FEEDBACK_MEANING = {
    "output_echo": "SERVO_OUTPUT_RAW: the pulse the flight controller writes (an echo, not a measurement)",
    "servo_position": "NAMED_VALUE_FLOAT SPOSn: a servo position the vehicle measures",
}


class VehicleError(RuntimeError):
    """The vehicle refused or never answered: a clear, final error."""


class EchoDelay:
    """How late the feedback shows a changed command: each command that differs from the one before
    is matched with the first feedback that reports it."""

    def __init__(self) -> None:
        self.sent: deque[tuple[float, int, tuple]] = deque(maxlen=256)
        self.delays_s: list[float] = []
        self.delays_steps: list[int] = []

    def command(self, now: float, step: int, pwm: tuple) -> None:
        if not self.sent or self.sent[-1][2] != pwm:
            self.sent.append((now, step, pwm))

    def feedback(self, now: float, step: int, pwm: tuple) -> None:
        for i in range(len(self.sent) - 1, -1, -1):
            when, sent_step, value = self.sent[i]
            if value == pwm:
                if len(self.delays_s) < 100_000:
                    self.delays_s.append(now - when)
                    self.delays_steps.append(step - sent_step)
                for _ in range(i + 1):  # this one and every older one are matched
                    self.sent.popleft()
                return

    def report(self) -> dict:
        if not self.delays_s:
            return {"changes_seen": 0}
        ms = np.asarray(self.delays_s) * 1e3
        steps = np.asarray(self.delays_steps)
        return {
            "changes_seen": len(ms),
            "ms": {
                "p50": float(np.percentile(ms, 50)),
                "p99": float(np.percentile(ms, 99)),
                "max": float(ms.max()),
            },
            "control_steps": {"p50": float(np.percentile(steps, 50)), "max": int(steps.max())},
        }


class MavlinkServos:
    """Actuator block over MAVLink (``reset``, ``deliver``, ``schedule`` like the other backends)."""

    def __init__(
        self,
        vehicle: Vehicle,
        device: str,
        faulty,
        node,
        step_s: float,
        lockstep: bool,
        baud: int = 115200,
        signing_key: str | None = None,
        wait_s: float = 10.0,
        sim_clock: bool = False,
        probe: bool = False,
    ) -> None:
        """``probe``: only connect (``hil vehicle check``): no set-up, no command, no trim at exit."""
        self.vehicle, self.node, self.faulty, self.h, self.lockstep = vehicle, node, faulty, step_s, lockstep
        self.sim_clock = sim_clock and lockstep
        self.schedule = faulty.schedule
        self.device = device or f"udpout:{HOST}:{MAVLINK_PORT}"
        self.key = read_key(signing_key) if signing_key else None
        self.info = vehicle.vehicle
        self.link = VehicleLink(
            self.device, self.info.target_system, self.info.target_component, baud, self.key
        )
        self.channels = [vehicle.channel(axis) for axis in AXES]
        self.controlled = [c for c in self.channels if c is not None]
        self.feedback = {c.servo: float(c.pwm_trim) for c in vehicle.channels}
        self.feedback_count = 0
        self.feedback_missed = False  # sim clock: the last vehicle step's feedback did not come
        self.rc: dict[int, int] = {}
        self.rc_count = 0
        self.params: dict[str, float] = {}
        self.acks: dict[int, int] = {}
        self.statustexts: list[str] = []  # every STATUSTEXT of the run (the last 1000)
        self.text_parts: dict[int, str] = {}
        self.signed_seen = False
        self.manual = False
        self.in_failsafe = False
        self.losses = 0
        self.refused: list[int] = []
        self.commands_sent = 0
        self.last_heartbeat_sent = 0.0
        self.last_heartbeat: float | None = None
        self.last_feedback: float | None = None
        self.heartbeat_after_loss: float | None = None
        self.lost_at = 0.0
        self.last_setup = 0.0
        self.recoveries: list[float] = []
        self.streams: dict[str, dict] = {}
        self.interval_s = step_s
        self.feedback_timeout_s = vehicle.vehicle.feedback_timeout_ms / 1e3
        self.every = 1
        self.next_command_t = -1.0
        self.step = 0
        self.t = 0.0  # the simulated time of the step being delivered
        self.last_feedback_t: float | None = None
        self.vehicle_time_us = -1
        self.echo = EchoDelay()
        self.closed = False
        self.running = False
        self.servo_angles = np.zeros(3)
        self.last_servo_torque = np.zeros(3)
        self.physical = False
        if probe:
            self.closed = True
            self._wait_heartbeat(wait_s)
            return
        atexit.register(self.close)
        if signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:  # SIGTERM: exit through atexit (trim)
            signal.signal(signal.SIGTERM, _exit_on_signal)
        self._start(wait_s)

    # --- messages -----------------------------------------------------------------------------
    def _send_heartbeat(self) -> None:
        self.link.mav.heartbeat_send(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE
        )
        self.last_heartbeat_sent = time.monotonic()

    def _command(self, command: int, *params, confirmation: int = 0) -> None:
        p = [*params, 0, 0, 0, 0, 0, 0, 0][:7]
        self.link.mav.command_long_send(
            self.info.target_system, self.info.target_component, command, confirmation, *p
        )

    def _absorb(self, msg) -> None:
        kind = msg.get_type()
        now = time.monotonic()
        self.signed_seen = self.signed_seen or is_signed(msg)
        if kind == "HEARTBEAT":
            self.last_heartbeat = now
            if self.in_failsafe and self.heartbeat_after_loss is None:
                self.heartbeat_after_loss = now
        elif kind == "SERVO_OUTPUT_RAW":
            self._servo_output(msg, now)
        elif kind == "NAMED_VALUE_FLOAT" and self.info.feedback == "servo_position":
            name = msg.name if isinstance(msg.name, str) else msg.name.decode(errors="replace")
            servo = int(name[4:]) if name.startswith("SPOS") and name[4:].isdigit() else 0
            if servo in self.feedback:
                self.feedback[servo] = float(msg.value)
                if servo == max(c.servo for c in self.controlled):  # the last of a report (ascending)
                    self._fed(now)
        elif kind == "RC_CHANNELS":
            self.rc = {i: getattr(msg, f"chan{i}_raw") for i in range(1, 19)}
            self.rc_count += 1
        elif kind == "COMMAND_ACK":
            self.acks[msg.command] = msg.result
            if msg.command == mavlink.MAV_CMD_DO_SET_SERVO and msg.result != mavlink.MAV_RESULT_ACCEPTED:
                self.refused.append(msg.result)
        elif kind == "STATUSTEXT":
            self._statustext(msg)
        elif kind == "SYSTEM_TIME":  # the stand-in's answer to a simulated-clock tick
            self.vehicle_time_us = msg.time_unix_usec
        elif kind == "PARAM_VALUE":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
            self.params[name] = float(msg.param_value)

    def _statustext(self, msg) -> None:
        """A STATUSTEXT, its chunks joined (MAVLink 2: one ``id``, 50 characters a chunk)."""
        text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
        text = text.rstrip("\x00")
        key = getattr(msg, "id", 0)
        if key:
            self.text_parts[key] = self.text_parts.get(key, "") + text
            if len(text) >= 50:  # not the last chunk
                return
            text = self.text_parts.pop(key)
        self.statustexts.append(text)
        del self.statustexts[:-1000]

    def _servo_output(self, msg, now: float) -> None:
        first = 16 * msg.port + 1  # port 0: outputs 1-16, port 1: 17-32
        mine = [c for c in self.controlled if first <= c.servo < first + 16]
        if not mine:
            return
        if self.info.feedback == "output_echo":
            for c in mine:
                self.feedback[c.servo] = float(getattr(msg, f"servo{c.servo - first + 1}_raw"))
            self._fed(now)
        pwm = tuple(int(getattr(msg, f"servo{c.servo - first + 1}_raw")) for c in mine)
        if len(mine) == len(self.controlled):
            self.echo.feedback(now, self.step, pwm)

    def _fed(self, now: float) -> None:
        self.last_feedback = now
        self.last_feedback_t = self.t
        self.feedback_count += 1

    def _pump(self, timeout_s: float = 0.0) -> None:
        if timeout_s > 0:
            self.link.wait(timeout_s)
        for msg in self.link.poll():
            self._absorb(msg)

    def _wait_for(self, done, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while not done():
            if time.monotonic() > end:
                return False
            self._pump(0.005)
        return True

    def _no_answer(self, what: str) -> VehicleError:
        """The vehicle's heartbeats arrive but it answers nothing: say why it may be."""
        hint = ""
        if self.signed_seen and self.key is None:
            hint = (
                ": the vehicle signs its messages (MAVLink 2 signing is on) and drops unsigned ones "
                "on every link but channel 0 (USB); give the bridge its key with --signing-key FILE, "
                "or install one with `hil vehicle setup-signing` over USB"
            )
        elif self.key is not None:
            hint = ": if the vehicle has another signing key, it drops this bridge's messages"
        return VehicleError(f"the vehicle on {self.device} did not answer {what}{hint}")

    # --- start-up -----------------------------------------------------------------------------
    def _start(self, wait_s: float) -> None:
        self._wait_heartbeat(wait_s)
        if self.info.check_parameters:
            self._check_parameters()
        self._check_flight_inputs()
        self._request_streams()
        if self.sim_clock:  # the stand-in's main loop ticks on SYSTEM_TIME: one tick at t = 0
            self.link.mav.system_time_send(0, 0)
        if not self._wait_for(lambda: self.rc_count > 0, 4 * self.info.rc_channels_interval_ms / 1e3 + 1.0):
            raise VehicleError(f"no RC_CHANNELS from the vehicle on {self.device} after requesting them")
        self._check_manual_switch()
        self._trims()
        self.node.event(
            "vehicle_ready",
            0.0,
            command=self.info.command,
            feedback=self.info.feedback,
            feedback_meaning=FEEDBACK_MEANING[self.info.feedback],
            control_rate_hz=1.0 / self.h,
            vehicle_rate_hz=1.0 / self.interval_s,
            command_every_steps=self.every,
        )
        self.node.log.info(
            "vehicle on %s: %s commands and %s feedback at %.0f Hz (control at %.0f Hz, every %d steps)",
            self.device,
            self.info.command,
            self.info.feedback,
            1.0 / self.interval_s,
            1.0 / self.h,
            self.every,
        )

    def _wait_heartbeat(self, wait_s: float) -> None:
        end = time.monotonic() + wait_s
        while self.last_heartbeat is None:
            if time.monotonic() > end:
                counts = self.link.signing()
                hint = ""
                if counts["rejected"]:
                    hint = (
                        f" ({counts['rejected']} messages refused by signing: "
                        f"{counts['bad']} badly signed, the others unsigned)"
                    )
                elif self.link.foreign:
                    hint = (
                        f" ({self.link.foreign} messages came from another system or component than "
                        f"{self.info.target_system}/{self.info.target_component}: the vehicle file's "
                        "target_system and target_component)"
                    )
                raise VehicleError(
                    f"no HEARTBEAT from the vehicle on {self.device} within {wait_s:g} s{hint}"
                )
            self._send_heartbeat()
            self._wait_for(lambda: self.last_heartbeat is not None, 0.2)

    def _read_parameters(self, names: list[str]) -> None:
        for _attempt in range(3):
            missing = [n for n in names if n not in self.params]
            if not missing:
                return
            for name in missing:
                self.link.mav.param_request_read_send(
                    self.info.target_system, self.info.target_component, name.encode(), -1
                )
            self._wait_for(lambda: all(n in self.params for n in names), 0.5)

    def _check_parameters(self) -> None:
        expected = expected_parameters(self.vehicle)
        names = [*expected, "SCHED_LOOP_RATE", "RC_OVERRIDE_TIME", *FLIGHT_INPUTS]
        self._read_parameters(names)
        if not self.params:
            raise self._no_answer("PARAM_REQUEST_READ")
        problems = []
        for name, value in expected.items():
            if name not in self.params:
                problems.append(f"{name} not reported")
            elif self.params[name] != value:
                problems.append(f"{name} is {self.params[name]:g} on the vehicle, {value:g} in the file")
        if problems:
            self.node.event("vehicle_mismatch", 0.0, problems=problems)
            raise VehicleError(
                f"the vehicle on {self.device} does not match the vehicle file {self.vehicle.source_path}: "
                + "; ".join(problems)
                + " (load `hil vehicle params` into the flight controller, or correct the file)"
            )

    def _check_flight_inputs(self) -> None:
        if self.info.command != "rc_override" or self.info.allow_flight_inputs:
            return
        self._read_parameters(list(FLIGHT_INPUTS))
        flight = {int(self.params.get(n, i + 1)): n for i, n in enumerate(FLIGHT_INPUTS)}
        for c in self.controlled:
            if c.rc_input in flight:
                raise VehicleError(
                    f"servo {c.servo} would be driven by overriding RC input {c.rc_input}, which is the "
                    f"vehicle's {flight[c.rc_input]}: a flight input. Use an output with "
                    "SERVOn_FUNCTION = 51-66 (RCINn) on a free RC input, or set allow_flight_inputs = true"
                )

    def _request_interval(self, name: str, msg_id: int, want_s: float) -> float:
        """Ask for ``msg_id`` every ``want_s``; on DENIED, the next whole ms, until accepted."""
        first_ms = max(1, int(want_s * 1e3 + 1e-9))
        denied: list[int] = []
        start = len(self.statustexts)
        for interval_ms in range(first_ms, LONGEST_INTERVAL_MS + 1):
            self.acks.pop(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, None)
            texts = len(self.statustexts)
            self._command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_ms * 1e3)
            if not self._wait_for(lambda: mavlink.MAV_CMD_SET_MESSAGE_INTERVAL in self.acks, 1.0):
                raise self._no_answer(f"MAV_CMD_SET_MESSAGE_INTERVAL for {name} (message {msg_id})")
            result = self.acks[mavlink.MAV_CMD_SET_MESSAGE_INTERVAL]
            if result == mavlink.MAV_RESULT_ACCEPTED:
                break
            denied.append(interval_ms)
            self._wait_for(lambda n=texts: len(self.statustexts) > n, 0.05)
        else:
            raise VehicleError(
                f"the vehicle denied every interval for {name} from {first_ms} to {LONGEST_INTERVAL_MS} ms"
            )
        said = [t for t in self.statustexts[start:] if "too fast" in t]
        if name in self.streams:  # requested again after a reconnection
            self.streams[name]["granted_ms"] = float(interval_ms)
            self.streams[name]["requested_again"] = self.streams[name].get("requested_again", 0) + 1
            return interval_ms / 1e3
        self.streams[name] = {
            "asked_ms": want_s * 1e3,
            "granted_ms": float(interval_ms),
            "denied_ms": [denied[0], denied[-1]] if denied else [],
            "statustext": said[-1] if said else None,
        }
        if denied:
            loop = self.params.get("SCHED_LOOP_RATE")
            loop_text = f"SCHED_LOOP_RATE = {loop:g}" if loop is not None else "SCHED_LOOP_RATE"
            self.node.log.warning(
                "vehicle: %s every %g ms was DENIED (%s); the fastest it accepts is %d ms (%.0f Hz). "
                "%s limits it: raise it on the vehicle for faster streams",
                name,
                want_s * 1e3,
                said[-1] if said else "no STATUSTEXT",
                interval_ms,
                1e3 / interval_ms,
                loop_text,
            )
            self.node.event(
                "vehicle_rate_limited",
                0.0,
                stream=name,
                asked_ms=want_s * 1e3,
                granted_ms=interval_ms,
                statustext=said[-1] if said else None,
                limited_by=loop_text,
            )
        return interval_ms / 1e3

    def _request_streams(self, again: bool = False) -> None:
        want = self.interval_s if again else self.h
        granted = self._request_interval("SERVO_OUTPUT_RAW", mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, want)
        self._request_interval(
            "RC_CHANNELS", mavlink.MAVLINK_MSG_ID_RC_CHANNELS, self.info.rc_channels_interval_ms / 1e3
        )
        self.interval_s = granted
        self.every = max(1, math.ceil(granted / self.h - 1e-9))
        # no feedback for this long: lost (at least FEEDBACK_INTERVALS of the granted interval)
        self.feedback_timeout_s = max(self.info.feedback_timeout_ms / 1e3, FEEDBACK_INTERVALS * granted)

    def _check_manual_switch(self) -> None:
        m = self.vehicle.manual
        pwm = self.rc.get(m.mode_channel, 0)
        if pwm > m.mode_threshold_us:
            raise VehicleError(
                f"the manual-mode switch (RC channel {m.mode_channel}) is on at start: {pwm} us > "
                f"{m.mode_threshold_us} us. Switch it off, or set manual.mode_channel to the switch "
                "the pilot uses (ArduPilot SITL holds channels 5 and 8 at 1800 us)"
            )

    def _trims(self) -> None:
        if self.info.command == "rc_override":
            self._send(np.zeros(3), trim=True)
            return
        for channel in self.controlled:  # confirmed: a refusal is a clear error now
            self.acks.pop(mavlink.MAV_CMD_DO_SET_SERVO, None)
            self._command(mavlink.MAV_CMD_DO_SET_SERVO, channel.servo, channel.pwm_trim, confirmation=1)
            if not self._wait_for(lambda: mavlink.MAV_CMD_DO_SET_SERVO in self.acks, 1.0):
                raise self._no_answer(f"MAV_CMD_DO_SET_SERVO for servo {channel.servo}")
            result = self.acks[mavlink.MAV_CMD_DO_SET_SERVO]
            if result != mavlink.MAV_RESULT_ACCEPTED:
                self._wait_for(lambda: any("in use" in t for t in self.statustexts), 0.05)
                said = [t for t in self.statustexts if "in use" in t]
                self.node.event("servo_refused", 0.0, servo=channel.servo, result=result)
                raise VehicleError(
                    f"the vehicle refused MAV_CMD_DO_SET_SERVO for servo {channel.servo} (result {result}"
                    + (f', "{said[-1]}"' if said else "")
                    + f"): ArduPilot accepts it only when SERVO{channel.servo}_FUNCTION is 0, 1, 22, 23, 28 "
                    'or 51-66; free the output, or use command = "rc_override"'
                )
        self.refused.clear()

    # --- running ------------------------------------------------------------------------------
    def reset(self) -> None:
        self.faulty.reset()

    def _pilot_torque(self) -> np.ndarray:
        m = self.vehicle.manual
        out = np.zeros(3)
        for i, ch in enumerate((m.roll_channel, m.pitch_channel, m.yaw_channel)):
            pwm = self.rc.get(ch, 1500)
            out[i] = m.full_torque_Nm * max(-1.0, min(1.0, (pwm - 1500) / 500.0))
        return out

    def _lost(self, t: float, now: float) -> tuple[bool, str]:
        if not self.link.up:
            return True, f"link closed ({self.link.down_reason})"
        if self.last_heartbeat is None or now - self.last_heartbeat > self.info.heartbeat_timeout_s:
            return True, "no HEARTBEAT"
        if self.sim_clock:  # simulated time: a host stall is not a lost vehicle
            if self.feedback_missed:
                return True, "no answer to SYSTEM_TIME"
            late = self.last_feedback_t is not None and t - self.last_feedback_t > self.feedback_timeout_s
            return late, "no feedback"
        late = self.last_feedback is not None and now - self.last_feedback > self.feedback_timeout_s
        return late, "no feedback"

    def _check_link(self, t: float) -> None:
        now = time.monotonic()
        lost, reason = self._lost(t, now)
        if lost and not self.in_failsafe:
            self.in_failsafe, self.losses, self.lost_at = True, self.losses + 1, now
            self.heartbeat_after_loss = None
            self.node.event("vehicle_link_lost", t, reason=reason, failsafe="servos to trim")
            return
        if not self.in_failsafe:
            return
        fed = self.last_feedback is not None and self.last_feedback > self.lost_at
        heard = self.heartbeat_after_loss is not None and self.link.up
        if heard and not fed and self.last_setup < self.heartbeat_after_loss and now - self.last_setup > 0.5:
            self.last_setup = now
            try:  # the vehicle came back (restarted, reconnected): its streams and our trims again
                self._request_streams(again=True)
                self._trims()
            except VehicleError as exc:
                self.node.log.warning("vehicle: set-up after reconnection failed: %s", exc)
                return
            self.feedback_missed = False
        if fed and not self._lost(t, now)[0]:  # feedback again: the failsafe ends
            self.in_failsafe = False
            assert self.last_feedback is not None
            after_ms = None
            if self.heartbeat_after_loss is not None:
                after_ms = (self.last_feedback - self.heartbeat_after_loss) * 1e3
                self.recoveries.append(after_ms)
            self.node.event(
                "vehicle_link_recovered",
                t,
                after_heartbeat_ms=after_ms,
                lost_for_ms=(now - self.lost_at) * 1e3,
                reconnects=self.link.reconnects,
            )

    def _send(self, torque: np.ndarray, trim: bool = False) -> None:
        pwm = {}
        for axis_index, channel in enumerate(self.channels):
            if channel is None:
                continue
            use_trim = trim or self.in_failsafe
            pwm[channel] = channel.pwm_trim if use_trim else self.vehicle.pwm(channel, torque[axis_index])
        if self.info.command == "rc_override":
            # channels 1-8: UINT16_MAX leaves a channel alone (0 would release it); 9-18: 0 leaves it alone
            chans = [UINT16_MAX] * 8 + [0] * 10
            for channel, value in pwm.items():
                assert channel.rc_input is not None
                chans[channel.rc_input - 1] = value
            self.link.mav.rc_channels_override_send(
                self.info.target_system, self.info.target_component, *chans
            )
        else:
            for channel, value in pwm.items():
                self._command(mavlink.MAV_CMD_DO_SET_SERVO, channel.servo, value)
        self.commands_sent += 1
        self.echo.command(time.monotonic(), self.step, tuple(pwm[c] for c in self.controlled))

    def deliver(self, t: float, commanded: np.ndarray) -> np.ndarray:
        if not self.running:  # the start-up trims are not part of the run's echo delay
            self.running = True
            self.echo = EchoDelay()
        self.step, self.t = int(round(t / self.h)), t
        if time.monotonic() - self.last_heartbeat_sent >= HEARTBEAT_PERIOD_S:
            self._send_heartbeat()
        self._pump()
        if self.refused and not self.in_failsafe:
            result = self.refused[0]
            self.node.event("servo_refused", t, result=result)
            raise VehicleError(f"the vehicle refused MAV_CMD_DO_SET_SERVO during the run (result {result})")
        self.refused.clear()
        m = self.vehicle.manual
        manual = self.rc.get(m.mode_channel, 0) > m.mode_threshold_us
        if manual != self.manual:
            self.manual = manual
            self.node.event(
                "manual_mode" if manual else "automatic_mode",
                t,
                rc_channel=m.mode_channel,
                pwm=self.rc.get(m.mode_channel),
            )
        self._check_link(t)
        if t + 1e-9 >= self.next_command_t:  # a vehicle step
            self.next_command_t = t + self.every * self.h - self.h / 2
            self._vehicle_step(t, self._pilot_torque() if self.manual else np.asarray(commanded, float))
        servo = np.zeros(3)
        for i, channel in enumerate(self.channels):
            if channel is not None and not self.in_failsafe:
                servo[i] = self.vehicle.torque(channel, self.feedback[channel.servo])
                self.servo_angles[i] = self.feedback[channel.servo]  # reported as PWM (us)
        self.last_servo_torque = servo
        return self.faulty.deliver(t, servo)

    def _vehicle_step(self, t: float, torque: np.ndarray) -> None:
        before = self.feedback_count
        self._send(torque)
        if self.sim_clock:  # after the commands (one socket: they arrive first): run the vehicle
            end_us = int(round((t + self.every * self.h) * 1e6))  # to the end of this vehicle step
            self.link.mav.system_time_send(end_us, (end_us // 1000) & 0xFFFFFFFF)
            wait_s = self.feedback_timeout_s if self.in_failsafe else SIM_CLOCK_FEEDBACK_WAIT_S
            self._wait_for(lambda: self.vehicle_time_us >= end_us or not self.link.up, wait_s)
            self.feedback_missed = self.vehicle_time_us < end_us
        elif self.lockstep and not self.in_failsafe:  # the feedback of this command, if it comes soon
            wait_s = min(1.5 * self.interval_s, self.feedback_timeout_s)
            self._wait_for(lambda: self.feedback_count > before or not self.link.up, wait_s)

    def forward_to(self, url: str) -> None:
        """A ground station beside the bench: the vehicle link forwarded to ``url`` and back."""
        self.link.forward_to(url)
        self.node.log.info("vehicle link forwarded to a ground station at %s", url)

    def neutral(self, t: float) -> None:
        """The controller went silent: command every servo to trim, and say so."""
        self._pump()
        self._send(np.zeros(3), trim=True)
        self.node.event("servos_neutral", t, reason="controller silent")

    def close(self) -> None:
        """Trim on the way out (every exit path the process lives through), then close the link."""
        if self.closed:
            return
        self.closed = True
        try:
            for _ in range(3):  # three times: a datagram may be lost
                self._send(np.zeros(3), trim=True)
            if self.sim_clock:  # the stand-in applies commands at its next tick
                end_us = int(round((self.t + (self.every + 1) * self.h) * 1e6))
                self.link.mav.system_time_send(end_us, (end_us // 1000) & 0xFFFFFFFF)
            self.trimmed_at_exit = True
        except Exception:
            self.trimmed_at_exit = False
        self.link.close()

    def report(self) -> dict:
        return {
            "device": self.device,
            "command": self.info.command,
            "feedback": self.info.feedback,
            "feedback_meaning": FEEDBACK_MEANING[self.info.feedback],
            "control_rate_hz": 1.0 / self.h,
            "vehicle_rate_hz": 1.0 / self.interval_s,
            "command_every_steps": self.every,
            "feedback_timeout_ms": self.feedback_timeout_s * 1e3,
            "streams": self.streams,
            "echo_delay": self.echo.report(),
            "parameters": {k: v for k, v in self.params.items()},
            "commands_sent": self.commands_sent,
            "feedback_received": self.feedback_count,
            "link_losses": self.losses,
            "recovered_after_heartbeat_ms": self.recoveries,
            "reconnects": self.link.reconnects,
            "foreign_messages": self.link.foreign,
            "ground_station": self.link.forwarded or None,
            "pymavlink_lines_muted": PYMAVLINK_SAID["lines"],
            "manual_at_end": self.manual,
            "failsafe_at_end": self.in_failsafe,
            "signing": self.link.signing(),
        }


def _exit_on_signal(signum, frame) -> None:
    raise SystemExit(128 + signum)
