"""The servo bridge's ``mavlink`` backend: a scaled vehicle's servos through its flight controller.

- **Link.** MAVLink 2, ardupilotmega dialect. The backend sends HEARTBEAT at 1 Hz and waits for
  the vehicle's. It requests SERVO_OUTPUT_RAW at the control rate and RC_CHANNELS at 50 Hz with
  MAV_CMD_SET_MESSAGE_INTERVAL.
- **Commands.** Torque becomes pulse width per the vehicle file's channel map (limits, trims,
  directions), sent every control step by MAV_CMD_DO_SET_SERVO or RC_CHANNELS_OVERRIDE. At start
  each channel is set to trim with a confirmed DO_SET_SERVO. A refusal (COMMAND_ACK DENIED, as
  ArduPilot answers for a servo whose function is not free) stops the bridge with an error that
  says what to change.
- **Feedback.** The delivered torque comes from the servos' reported outputs, mapped back to
  torque, then the scenario's scheduled fault (6): the loop closes through the vehicle. In lockstep
  the backend waits for the next SERVO_OUTPUT_RAW after its command, up to the feedback timeout.
- **Simulated clock** (``sim_clock``, lockstep with a vehicle that follows it, such as
  ``hil fake-vehicle --clock sim``): after each step's commands the backend sends SYSTEM_TIME with
  ``time_unix_usec`` = the simulated time at the end of the step. The vehicle runs its servos to
  that time and reports them, so the servos' lag is in simulated time, however fast or slow the
  lockstep runs (ArduPilot SITL's lockstep, where the simulator drives the autopilot's clock).
  The feedback of a step may then take up to ``SIM_CLOCK_FEEDBACK_WAIT_S`` (a host stall is not
  a lost vehicle); HEARTBEAT still times out on the wall clock. Never sent to a real vehicle:
  ArduPilot would take it as the wall-clock date.
- **Failsafe.** No HEARTBEAT for ``heartbeat_timeout_s``, or no feedback for
  ``feedback_timeout_ms``: the servos are commanded to trim (neutral), the delivered torque is
  taken as zero, and an event is recorded. Recovery is recorded too.
- **Manual mode** (the paper's control sticks). The vehicle's RC input (RC_CHANNELS) switches it:
  mode channel above the threshold. The pilot's sticks then replace the controller's torque, and
  the switch is logged.
"""

from __future__ import annotations

import time

import numpy as np

from hil import AXES
from hil.config.vehicle import Vehicle
from hil.io.keys import read_key
from servo_bridge.mavlink_link import connect, drain, mavlink, signing_counts

# sim clock: how long a step waits for its feedback before the link counts as lost (the plant's
# own lockstep timeout is 1 s); in failsafe, the vehicle's feedback timeout (to see it recover)
SIM_CLOCK_FEEDBACK_WAIT_S = 0.5


class VehicleError(RuntimeError):
    """The vehicle refused or never answered: a clear, final error."""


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
    ) -> None:
        self.vehicle, self.node, self.faulty, self.h, self.lockstep = vehicle, node, faulty, step_s, lockstep
        self.sim_clock = sim_clock and lockstep
        self.feedback_missed = False  # sim clock: the last step's feedback did not come in time
        self.schedule = faulty.schedule
        self.device = device
        key = read_key(signing_key) if signing_key else None
        self.conn = connect(device, 255, 190, baud=baud, key=key)
        self.info = vehicle.vehicle
        self.channels = [vehicle.channel(axis) for axis in AXES]
        self.feedback = {c.servo: float(c.pwm_trim) for c in vehicle.channels}
        self.feedback_count = 0
        self.rc: dict[int, int] = {}
        self.manual = False
        self.in_failsafe = False
        self.refused: list[int] = []
        self.commands_sent = 0
        self.last_heartbeat_sent = 0.0
        self.last_heartbeat = None
        self.last_feedback = None
        self.servo_angles = np.zeros(3)
        self.last_servo_torque = np.zeros(3)
        self.physical = False
        self._connect(wait_s)

    # --- start-up ---------------------------------------------------------------------------
    def _send_heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE
        )
        self.last_heartbeat_sent = time.monotonic()

    def _command(self, command: int, *params, confirmation: int = 0) -> None:
        p = [*params, 0, 0, 0, 0, 0, 0, 0][:7]
        self.conn.mav.command_long_send(
            self.info.target_system, self.info.target_component, command, confirmation, *p
        )

    def _wait_ack(self, command: int, timeout_s: float) -> int | None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            msg = self.conn.recv_match(
                type=["COMMAND_ACK", "HEARTBEAT", "SERVO_OUTPUT_RAW", "RC_CHANNELS"],
                blocking=True,
                timeout=0.05,
            )
            if msg is None:
                continue
            self._absorb(msg)
            if msg.get_type() == "COMMAND_ACK" and msg.command == command:
                return msg.result
        return None

    def _connect(self, wait_s: float) -> None:
        end = time.monotonic() + wait_s
        while self.last_heartbeat is None:
            if time.monotonic() > end:
                counts = signing_counts(self.conn)
                hint = ""
                if counts["rejected"]:
                    hint = (
                        f" ({counts['rejected']} messages refused by signing: "
                        f"{counts['bad']} badly signed, the others unsigned)"
                    )
                raise VehicleError(
                    f"no HEARTBEAT from the vehicle on {self.device} within {wait_s:g} s{hint}"
                )
            self._send_heartbeat()
            msg = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if msg is not None:
                self._absorb(msg)
        for msg_id, interval_s in (
            (mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, self.h),
            (mavlink.MAVLINK_MSG_ID_RC_CHANNELS, 0.02),
        ):
            self._command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_s * 1e6)
            if self._wait_ack(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 2.0) != mavlink.MAV_RESULT_ACCEPTED:
                raise VehicleError(
                    f"the vehicle did not accept MAV_CMD_SET_MESSAGE_INTERVAL for message {msg_id}"
                )
        if self.info.command == "do_set_servo":
            for channel in self.vehicle.channels:  # set trim, confirmed: a refusal is a clear error now
                self._command(mavlink.MAV_CMD_DO_SET_SERVO, channel.servo, channel.pwm_trim, confirmation=1)
                result = self._wait_ack(mavlink.MAV_CMD_DO_SET_SERVO, 2.0)
                if result != mavlink.MAV_RESULT_ACCEPTED:
                    self.node.event("servo_refused", 0.0, servo=channel.servo, result=result)
                    allowed = "0, 1, 22, 23 or 51-66"
                    raise VehicleError(
                        f"the vehicle refused MAV_CMD_DO_SET_SERVO for servo {channel.servo} "
                        f"(result {result}): ArduPilot accepts it only when SERVO{channel.servo}_FUNCTION is "
                        f'{allowed}; free the output (vehicle file: function) or use command = "rc_override"'
                    )
        self.node.log.info("vehicle on %s: heartbeat, streams and channels ready", self.device)

    # --- running ----------------------------------------------------------------------------
    def _absorb(self, msg) -> None:
        kind = msg.get_type()
        now = time.monotonic()
        if kind == "HEARTBEAT":
            self.last_heartbeat = now
        elif kind == "SERVO_OUTPUT_RAW":
            for servo in self.feedback:
                self.feedback[servo] = float(getattr(msg, f"servo{servo}_raw"))
            self.last_feedback = now
            self.feedback_count += 1
        elif kind == "RC_CHANNELS":
            self.rc = {i: getattr(msg, f"chan{i}_raw") for i in range(1, 19)}
        elif kind == "COMMAND_ACK" and msg.command == mavlink.MAV_CMD_DO_SET_SERVO and msg.result != 0:
            self.refused.append(msg.result)

    def reset(self) -> None:
        self.faulty.reset()

    def _pilot_torque(self) -> np.ndarray:
        m = self.vehicle.manual
        out = np.zeros(3)
        for i, ch in enumerate((m.roll_channel, m.pitch_channel, m.yaw_channel)):
            pwm = self.rc.get(ch, 1500)
            out[i] = m.full_torque_Nm * max(-1.0, min(1.0, (pwm - 1500) / 500.0))
        return out

    def _check_link(self, t: float) -> None:
        now = time.monotonic()
        hb_lost = self.last_heartbeat is None or now - self.last_heartbeat > self.info.heartbeat_timeout_s
        if self.sim_clock:  # no step, no feedback: lost only when a step's feedback did not come
            fb_lost = self.feedback_missed
        else:
            fb_lost = (
                self.last_feedback is not None
                and now - self.last_feedback > self.info.feedback_timeout_ms / 1e3
            )
        lost = hb_lost or fb_lost
        if lost and not self.in_failsafe:
            self.in_failsafe = True
            self.node.event(
                "vehicle_link_lost",
                t,
                heartbeat_lost=hb_lost,
                feedback_lost=fb_lost,
                failsafe="servos to trim",
            )
        elif not lost and self.in_failsafe:
            self.in_failsafe = False
            self.node.event("vehicle_link_recovered", t)

    def _send(self, torque: np.ndarray) -> None:
        pwm = {}
        for axis_index, channel in enumerate(self.channels):
            if channel is None:
                continue
            pwm[channel.servo] = (
                channel.pwm_trim if self.in_failsafe else self.vehicle.pwm(channel, torque[axis_index])
            )
        if self.info.command == "rc_override":
            chans = [0] * 18
            for servo, value in pwm.items():
                chans[servo - 1] = value
            self.conn.mav.rc_channels_override_send(
                self.info.target_system, self.info.target_component, *chans
            )
        else:
            for servo, value in pwm.items():
                self._command(mavlink.MAV_CMD_DO_SET_SERVO, servo, value)
        self.commands_sent += 1

    def deliver(self, t: float, commanded: np.ndarray) -> np.ndarray:
        if time.monotonic() - self.last_heartbeat_sent >= 1.0:
            self._send_heartbeat()
        for msg in drain(self.conn):
            self._absorb(msg)
        if self.refused:
            result = self.refused[0]
            self.node.event("servo_refused", t, result=result)
            raise VehicleError(f"the vehicle refused MAV_CMD_DO_SET_SERVO during the run (result {result})")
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
        torque = self._pilot_torque() if self.manual else np.asarray(commanded, float)
        before = self.feedback_count
        self._send(torque)
        if self.sim_clock:  # after the commands (one socket: they arrive first): run to t + h
            end_us = int(round((t + self.h) * 1e6))
            self.conn.mav.system_time_send(end_us, (end_us // 1000) & 0xFFFFFFFF)
        if self.lockstep and (self.sim_clock or not self.in_failsafe):
            wait_s = self.info.feedback_timeout_ms / 1e3
            if self.sim_clock and not self.in_failsafe:  # a host stall is not a lost vehicle
                wait_s = max(wait_s, SIM_CLOCK_FEEDBACK_WAIT_S)
            end = time.monotonic() + wait_s
            while self.feedback_count == before and time.monotonic() < end:
                msg = self.conn.recv_match(blocking=True, timeout=0.002)
                if msg is not None:
                    self._absorb(msg)
            self.feedback_missed = self.feedback_count == before
        servo = np.zeros(3)
        for i, channel in enumerate(self.channels):
            if channel is not None and not self.in_failsafe:
                servo[i] = self.vehicle.torque(channel, self.feedback[channel.servo])
                self.servo_angles[i] = self.feedback[channel.servo]  # reported as PWM (us)
        self.last_servo_torque = servo
        return self.faulty.deliver(t, servo)

    def neutral(self, t: float) -> None:
        """The controller went silent: command every servo to trim, and say so."""
        for msg in drain(self.conn):
            self._absorb(msg)
        saved, self.in_failsafe = self.in_failsafe, True
        self._send(np.zeros(3))
        self.in_failsafe = saved
        self.node.event("servos_neutral", t, reason="controller silent")

    def report(self) -> dict:
        return {
            "device": self.device,
            "commands_sent": self.commands_sent,
            "feedback_received": self.feedback_count,
            "manual_at_end": self.manual,
            "failsafe_at_end": self.in_failsafe,
            "signing": signing_counts(self.conn),
        }
