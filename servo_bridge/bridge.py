"""The servo bridge: COMMAND in, servos driven, DELIVERED torque out to the plant.

Backend ``bldc`` (default when no vehicle is attached): the BLDC servo emulator of
:mod:`hil.core.bldc` on every channel, then the fault model (6) from the scenario's schedule (or the
servos' physical faults). Backend ``ideal``: no servo dynamics, ``tau_c = eta tau + T'_e`` exactly,
which is what the in-process simulator does for the paper's scenarios.

Commands older than the last one used are dropped (duplicate or out of order). A gap of ``n``
steps is integrated, not jumped: the servos run ``(n - 1) h`` on the command they hold, then one
period on the new one (:func:`hil.core.bldc.servo_hold`, sound for any gap). A torque beyond the
limit is clipped to it (counted, ``commands_clipped``); a non-finite one never gets past
:func:`hil.io.protocol.decode`. When commands stop for ``peer_timeout_ms`` an event is recorded
and the stretch is counted as failsafe time (``failsafe_s``, ``failsafe_longest_s``, simulated
seconds); the plant's watchdog decides what the vehicle feels.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

import numpy as np

from hil.config.scenario import build_actuator
from hil.core.bldc import ActuatorPeriod, ServoConfig
from hil.core.plausibility import EventThrottle, command_limit
from hil.io.protocol import INDEX, ControlCode, Message, MessageType, StepOrder, decode, encode, payload
from hil.realtime.node import (
    Node,
    link_summary,
    node_endpoint,
    node_scenario,
    row_log,
    rss_mb,
    run_node,
)
from hil.realtime.options import BRIDGE, add_options
from hil.realtime.timing import percentiles, wall_period_ns
from hil.realtime.transport import PeriodicArrival, PeriodicReceiver, parse_address

RECEIVED = {MessageType.COMMAND, MessageType.CONTROL}  # what the bridge takes on its socket
TORQUE = INDEX[MessageType.COMMAND]["torque"]  # the commanded torque's row of a COMMAND's values


class SilenceLog:
    """The stretches the controller was silent (longer than the peer timeout), in simulated time:
    the steps between the last command before the silence and the first after it."""

    def __init__(self) -> None:
        self.total_s = 0.0
        self.longest_s = 0.0

    def add(self, seconds: float) -> None:
        self.total_s += seconds
        self.longest_s = max(self.longest_s, seconds)

    def end(self, last_step: int, step: int, h: float) -> None:
        self.add(max(step - last_step - 1, 0) * h)


class ServoBridge(PeriodicReceiver):
    def __init__(self, args: argparse.Namespace, node: Node) -> None:
        self.args, self.node = args, node
        self.scenario, self.h = node_scenario(args)
        if args.delay_steps is not None:  # a lockstep delay of whole steps on the command link
            self.scenario = replace(
                self.scenario,
                scenario=replace(self.scenario.scenario, actuation_delay_steps=args.delay_steps),
            )
        self.period_ns = wall_period_ns(
            self.h, args, {"--peer-timeout-ms": args.peer_timeout_ms}, mavlink=args.backend == "mavlink"
        )
        self.last_arrival_ns = 0
        self.arrivals = PeriodicArrival(self.period_ns)
        servo = self.scenario.servo
        if args.backend == "ideal":
            servo = replace(servo or ServoConfig(), dynamics="ideal", fault_source="schedule")
        elif args.backend == "bldc" and servo is None:
            servo = ServoConfig()
        elif args.backend == "scenario":
            servo = "scenario"
        if args.backend == "mavlink":
            from hil.config.scenario import build_fault_schedule
            from hil.config.vehicle import load_vehicle
            from hil.core.faults import FaultyActuator
            from hil.realtime.node import UsageError
            from servo_bridge.mavlink_backend import MavlinkServos, VehicleError

            faulty = FaultyActuator(
                build_fault_schedule(self.scenario), self.scenario.scenario.actuation_delay_steps
            )
            try:
                self.actuator = MavlinkServos(
                    load_vehicle(args.vehicle),
                    args.device,
                    faulty,
                    node,
                    self.h,
                    lockstep=args.lockstep,
                    baud=args.baud,
                    signing_key=args.signing_key,
                    sim_clock=args.sim_clock,
                )
            except (VehicleError, OSError, ValueError, OverflowError, ImportError) as exc:
                # the vehicle refused, never answered, or its URL cannot be opened: before the run
                # started, so one line and exit 2, as a bad option is
                raise UsageError(f"--device {args.device}: {exc}") from None
            if args.ground_station:  # a pilot's ground station sees the vehicle during the run
                self.actuator.forward_to(args.ground_station)
            self.local_actuator = faulty  # the part of the actuation that runs in this process
        else:
            self.actuator = build_actuator(self.scenario, servo)
            self.local_actuator = self.actuator
        # enforced here whatever the controller sends: the scenario's limit, --torque-limit-Nm, and
        # always a sanity cap of 1e8 N m (20 times the largest torque any paper scenario commands)
        self.torque_limit = command_limit(args.torque_limit_Nm, self.scenario.scenario.torque_limit_Nm)
        self.endpoint = node_endpoint(args, "bridge", node)
        self.plant = parse_address(args.plant)
        self.link = self.endpoint.link("command")
        self.order = StepOrder(self.link)  # new, duplicate, reordered or a plant reset (hil.io.protocol)
        self.stop = False
        # each command with its stamps (Endpoint.receive_all): its header's send time, its kernel
        # arrival and its read, CLOCK_REALTIME ns; the loop's breakdown per hop
        self.queue: list[tuple[Message, tuple[int, int, int]]] = []
        # the DELIVERED payload, made once: each command's outputs are written into its rows (views)
        self.values = payload(
            MessageType.DELIVERED, delivered=0.0, servo_torque=0.0, efficiency=1.0, bias=0.0, servo_angle=0.0
        )
        rows = INDEX[MessageType.DELIVERED]
        self.delivered, self.servo_torque, self.efficiency, self.bias, self.angles = (
            self.values[rows[name]]
            for name in ("delivered", "servo_torque", "efficiency", "bias", "servo_angle")
        )
        if args.backend == "mavlink":
            self.period = self.vehicle_period
        else:  # the servos and the fault model here, in one compiled call per command
            self.period = ActuatorPeriod(
                self.actuator, self.servo_torque, self.delivered, self.efficiency, self.bias, self.angles
            ).run
        self.last_values: np.ndarray | None = None
        self.clipped = 0
        self.clips = EventThrottle(1.0)  # the command_clipped events
        self.silences = SilenceLog()
        self.records = row_log(
            node.out,
            "bridge",
            [
                ("step", 1),
                ("commanded", 3),
                ("servo", 3),
                ("delivered", 3),
                ("efficiency", 3),
                ("bias", 3),
                ("angle", 3),
                ("reply_ns", 1),
                ("transit_ns", 1),
                ("wake_ns", 1),
                ("turnaround_ns", 1),
            ],
        )

    def handle(self, data: bytes, source) -> None:
        message = self.link.accept(data, RECEIVED, source)
        if message is None:
            return
        if message.kind == MessageType.CONTROL:
            if message.code == ControlCode.STOP:
                self.stop = True
            return
        self.last_arrival_ns = time.monotonic_ns()
        self.arrivals.observe(message.step, self.last_arrival_ns)
        self.queue.append((message, (message.send_time_ns, self.endpoint.arrival_ns, self.endpoint.read_ns)))

    def process(self, message: Message, stamps: tuple[int, int, int] = (0, 0, 0)) -> None:
        """Drive the servos with one command; ``stamps``: its send time, kernel arrival, read (ns)."""
        start = time.monotonic_ns()
        step = message.step
        order = self.order.classify(message)
        if order == "reset":
            self.actuator.reset()
            self.order.reset()
            self.node.event("plant_reset", 0.0)
        elif order != "new":
            if order == "duplicate":
                self.link.discard("duplicate")
                if self.last_values is not None:  # resend, do not move the servos again
                    self.endpoint.send(
                        "delivered",
                        self.plant,
                        MessageType.DELIVERED,
                        step,
                        message.sim_time_ns,
                        values=self.last_values,
                    )
            else:
                self.link.discard("out_of_order")
            return
        periods = 1 if self.order.last_step < 0 else step - self.order.last_step
        command = self.bounded(message.values[TORQUE], step)  # a COMMAND always has its values
        self.period(step * self.h, self.h, periods, command)
        values = self.values
        self.endpoint.send(
            "delivered", self.plant, MessageType.DELIVERED, step, message.sim_time_ns, values=values
        )
        sent, (command_sent, arrival, read) = self.endpoint.send_ns, stamps
        self.last_values = values  # the next command overwrites it: a duplicate before then gets it
        self.records.append(
            step,
            command,
            self.servo_torque,
            self.delivered,
            self.efficiency,
            self.bias,
            self.angles,
            time.monotonic_ns() - start,
            arrival - command_sent,  # the command's transit: the controller's send to the arrival
            read - arrival,  # this process's wake-up
            sent - read,  # the read to the delivered torque's send (decode, servos, encode)
        )
        self.order.use(message)

    def vehicle_period(self, t: float, dt: float, periods: int, command: np.ndarray) -> None:
        """A vehicle's servos over MAVLink (their outputs reported in us), then the local fault model
        (6): the outputs into the DELIVERED rows, as :class:`hil.core.bldc.ActuatorPeriod` writes
        them for the local servos. The vehicle's servos run in real time, so a gap is not replayed."""
        self.delivered[:] = self.actuator.deliver(t, command)
        self.efficiency[:], self.bias[:] = self.actuator.schedule.at(t)
        self.servo_torque[:] = self.actuator.last_servo_torque
        self.angles[:] = self.actuator.servo_angles

    def bounded(self, torque: np.ndarray, step: int) -> np.ndarray:
        """The commanded torque clipped to the limit (each clip counted, and recorded as a
        ``command_clipped`` event: the first, then at most one a second): the servos never see more.
        The control stack already holds a law to the scenario's ``torque_limit_Nm``, so a clip here
        is the bridge's sanity cap (1e8 N m) or a smaller ``--torque-limit-Nm``: a run the
        in-process simulator, which has neither, does not reproduce.

        A torque inside the limit on every axis (the common case: three comparisons of Python
        floats) is the command as it is; any other takes ``np.clip``, which returns the same values
        for the first case, so both give the same command."""
        x, y, z = torque.tolist()
        limit = self.torque_limit
        if -limit <= x <= limit and -limit <= y <= limit and -limit <= z <= limit:
            return torque
        command = np.clip(torque, -limit, limit)
        if not np.array_equal(command, torque):
            self.clipped += 1
            t = step * self.h
            if self.clips.record(t):
                largest = float(np.max(np.abs(torque)))
                self.node.event(
                    "command_clipped", t, step=int(step), limit_Nm=limit, torque_abs_max_Nm=largest,
                    count=self.clips.count,
                )  # fmt: skip
        return command

    def warm(self) -> None:
        """Compile (or load) the kernels of the fault model and the servos before saying ready: a
        first call costs about 0.3 s, which would age the first torques. They are warmed on a
        torque as :func:`hil.io.protocol.decode` gives it and on one as ``np.clip`` makes it (the
        two kinds of command :meth:`bounded` returns), then reset. Over MAVLink only the local
        fault model runs here; the vehicle gets nothing before the run."""
        zeros = np.zeros((len(INDEX[MessageType.COMMAND]), 3))
        decoded = decode(encode(MessageType.COMMAND, 0, 0, 0, values=zeros)).field("torque")
        for command in (decoded, np.zeros(3)):
            if self.args.backend == "mavlink":
                self.local_actuator.deliver(0.0, command)
            else:
                self.period(0.0, self.h, 2, command)  # two periods: the gap's hold too
        self.local_actuator.reset()

    def main(self) -> int:
        self.warm()
        self.node.ready(self.endpoint.address)
        last = time.monotonic()
        started, silent, last_silent_step = False, False, -1
        timeout_s = self.args.peer_timeout_ms / 1e3
        while not self.stop:
            if self.waiter(last + timeout_s if started and not silent else None):
                self.endpoint.receive_all(self.handle)
            if self.queue:
                queue, self.queue = self.queue, []
                for message, stamps in queue:
                    self.process(message, stamps)
                if silent:
                    silent = False
                    self.silences.end(last_silent_step, self.order.last_step, self.h)
                    self.node.event("controller_recovered", self.order.last_step * self.h)
                last, started = time.monotonic(), True
                continue
            quiet = time.monotonic() - last
            if started and not silent and quiet > timeout_s:
                silent, last_silent_step = True, self.order.last_step
                self.node.event(
                    "controller_silent", max(self.order.last_step, 0) * self.h, silent_ms=quiet * 1e3
                )
                if hasattr(self.actuator, "neutral"):  # a real vehicle's servos go to neutral
                    self.actuator.neutral(max(self.order.last_step, 0) * self.h)
            # give up: a clean stop, a failed loop (before the first command, the others may still start)
            if quiet > (self.args.exit_after_s if started else self.args.start_timeout_s):
                self.node.event(
                    "peer_lost", max(self.order.last_step, 0) * self.h, silent_s=quiet,
                    reason="no command from the controller",
                )  # fmt: skip
                break
        self.endpoint.receive_all(self.handle)
        for message, stamps in self.queue:
            self.process(message, stamps)
        if silent:  # silent to the end: the stretch so far, at the run's time scale
            self.silences.add((time.monotonic() - last) * float(self.args.time_scale))
        self.finish()
        return 0

    def finish(self) -> None:
        self.node.report["rss_mb_before_save"] = rss_mb()
        arrays = self.records.read()
        arrays["step"] = arrays["step"].astype(np.int64)
        self.node.save_arrays(**arrays)
        angles = arrays["angle"] if len(arrays["angle"]) else np.zeros((0, 3))
        if hasattr(self.actuator, "report"):
            self.node.report["mavlink"] = self.actuator.report()
        self.node.report.update(
            {
                "backend": self.args.backend,
                "servo_dynamics": getattr(self.actuator, "bank", None)
                and self.actuator.bank.configs[0].dynamics,
                "commands_used": int(len(arrays["step"])),
                "commands_clipped": self.clipped,
                "failsafe_s": self.silences.total_s,
                "failsafe_longest_s": self.silences.longest_s,
                "rate_limited": self.endpoint.rate_limited,
                "truncated": self.endpoint.truncated,
                "reply_us": percentiles(arrays["reply_ns"] * 1e-3, ("p50", "p99", "max")),
                "servo_angle_abs_max_rad": percentiles(np.abs(angles).max(axis=1), ("p50", "max")),
                "links": {
                    "command": link_summary(self.link),
                    "delivered_sent": self.endpoint.sent.get("delivered", 0),
                },
            }
        )
        self.endpoint.close()


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_options(p, BRIDGE)  # defined in hil.realtime.options, where `hil run` finds them too


def main(argv: list[str] | None = None) -> int:
    return run_node("bridge", "hil bridge", __doc__.splitlines()[0], add_arguments, ServoBridge, argv)


if __name__ == "__main__":
    sys.exit(main())
