"""The controller client: receives STATE, runs FPBSMC + SMDO (or a baseline), sends COMMAND.

It always controls the freshest state: when several states wait in the socket, the older ones
are dropped as *stale*; a state older than the last one used is dropped as *out of order*, the
same step again as a *duplicate*. A state sent after the last one used (a newer sequence number)
with an earlier step means the plant was reset (:class:`hil.io.protocol.StepOrder`): the control
stack and the reference restart.
Across a gap of ``n`` steps the SMDO integrates over ``n h``, so the controller keeps working.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from hil.config.scenario import build_control, build_reference, cases
from hil.core.plants.base import Measurement
from hil.io.protocol import ControlCode, Message, MessageType, StepOrder, payload
from hil.realtime.node import (
    Node,
    link_summary,
    node_endpoint,
    node_scenario,
    row_log,
    rss_mb,
    run_node,
)
from hil.realtime.options import CONTROLLER_CLIENT, add_options
from hil.realtime.timing import percentiles, wall_period_ns
from hil.realtime.transport import PeriodicArrival, PeriodicReceiver, parse_address


class ControllerClient(PeriodicReceiver):
    def __init__(self, args: argparse.Namespace, node: Node) -> None:
        self.args, self.node = args, node
        self.scenario, self.h = node_scenario(args)
        self.period_ns = wall_period_ns(self.h, args, {"--peer-timeout-ms": args.peer_timeout_ms})
        self.last_arrival_ns = 0
        self.arrivals = PeriodicArrival(self.period_ns)
        controller, observer = cases(self.scenario)[0]
        self.controller_name = args.controller or controller
        self.observer_enabled = observer if args.smdo is None else args.smdo == "on"
        self.control = build_control(self.scenario, self.controller_name, self.observer_enabled)
        self.reference = build_reference(self.scenario)
        self.endpoint = node_endpoint(args, "controller", node)
        self.bridge = parse_address(args.bridge)
        self.link = self.endpoint.link("state")
        self.order = StepOrder(self.link)  # new, duplicate, reordered or a plant reset (hil.io.protocol)
        self.stop = False
        self.pending: Message | None = None
        self.records = row_log(
            node.out,
            "controller",
            [
                ("step", 1),
                ("attitude", 3),
                ("rate", 3),
                ("reference", 3),
                ("reference_rate", 3),
                ("torque", 3),
                ("estimate", 3),
                ("bound", 3),
                ("breached", 3),
                ("compute_ns", 1),
                ("reply_ns", 1),
            ],
        )
        self.silent = False
        self.resets = 0
        self.last_values: np.ndarray | None = None

    def handle(self, data: bytes, source) -> None:
        message = self.link.accept(data, {MessageType.STATE, MessageType.CONTROL}, source)
        if message is None:
            return
        if message.kind == MessageType.CONTROL:
            if message.code == ControlCode.STOP:
                self.stop = True
            return
        self.last_arrival_ns = time.monotonic_ns()
        self.arrivals.observe(message.step, self.last_arrival_ns)
        if self.pending is not None:
            if StepOrder.supersedes(message, self.pending):
                self.link.discard("stale")  # a newer state is here: the older one is not used
                self.pending = message
            else:
                self.link.discard("duplicate" if message.step == self.pending.step else "out_of_order")
            return
        self.pending = message

    def reset(self) -> None:
        self.control.reset()
        self.reference.reset()
        self.order.reset()
        self.resets += 1
        self.node.event("plant_reset", 0.0)

    def process(self, message: Message) -> None:
        step = message.step
        order = self.order.classify(message)
        if order == "reset":
            self.reset()
        elif order != "new":
            if order == "duplicate":
                self.link.discard("duplicate")
                if self.last_values is not None:  # the plant resent it: our reply was lost
                    self.endpoint.send(
                        "command",
                        self.bridge,
                        MessageType.COMMAND,
                        step,
                        message.sim_time_ns,
                        values=self.last_values,
                    )
            else:
                self.link.discard("out_of_order")
            return
        dt = self.h if self.order.last_step < 0 else (step - self.order.last_step) * self.h
        if self.order.last_step >= 0 and step - self.order.last_step > 1:
            self.node.log.info("gap of %d steps before step %d", step - self.order.last_step - 1, step)
        t = step * self.h
        start = time.perf_counter_ns()
        measurement = Measurement(message.field("attitude").copy(), message.field("attitude_rate").copy())
        ref = self.reference.sample(t)
        out = self.control.step(t, measurement, ref, dt)
        computed = time.perf_counter_ns()
        bound = np.full(3, -1.0)
        if out.bound is not None:
            bound = np.asarray(out.bound, float)
        values = payload(
            MessageType.COMMAND,
            torque=out.torque,
            disturbance_estimate=out.disturbance_estimate,
            reference=ref.attitude,
            reference_rate=ref.rate,
            bound=bound,
        )
        self.endpoint.send(
            "command", self.bridge, MessageType.COMMAND, step, message.sim_time_ns, values=values
        )
        self.last_values = values
        breached = np.zeros(3) if out.breached is None else np.asarray(out.breached, float)
        self.records.append(
            step,
            measurement.attitude,
            measurement.attitude_rate,
            ref.attitude,
            ref.rate,
            out.torque,
            out.disturbance_estimate,
            bound,
            breached,
            computed - start,
            time.monotonic_ns() - self.last_arrival_ns,
        )
        self.order.use(message)

    def main(self) -> int:
        # warm up the control stack (first-call costs) on a copy of nothing: reset afterwards
        self.control.step(0.0, Measurement(np.zeros(3), np.zeros(3)), self.reference.sample(0.0), self.h)
        self.control.reset()
        self.reference.reset()
        self.node.ready(self.endpoint.address)
        last_arrival = time.monotonic()
        started = False
        timeout_s = self.args.peer_timeout_ms / 1e3
        while not self.stop:
            if self.waiter(last_arrival + timeout_s if started and not self.silent else None):
                self.endpoint.receive_all(self.handle)
            if self.pending is not None:
                message, self.pending = self.pending, None
                last_arrival = time.monotonic()
                started = True
                if self.silent:
                    self.silent = False
                    self.node.event("plant_recovered", message.step * self.h)
                self.process(message)
                continue
            silent_for = time.monotonic() - last_arrival
            if started and not self.silent and silent_for > timeout_s:
                self.silent = True
                self.node.event(
                    "plant_silent", max(self.order.last_step, 0) * self.h, silent_ms=silent_for * 1e3
                )
            if silent_for > self.args.exit_after_s:
                raise RuntimeError(f"no state from the plant for {silent_for:.1f} s")
        self.endpoint.receive_all(self.handle)
        self.finish()
        return 0

    def finish(self) -> None:
        self.node.report["rss_mb_before_save"] = rss_mb()
        arrays = self.records.read()
        arrays["step"] = arrays["step"].astype(np.int64)
        arrays["breached"] = arrays["breached"] > 0.5
        self.node.save_arrays(**arrays)
        compute = arrays["compute_ns"] * 1e-3 if len(arrays["compute_ns"]) else np.array([])
        reply = arrays["reply_ns"] * 1e-3 if len(arrays["reply_ns"]) else np.array([])
        self.node.report.update(
            {
                "controller": self.controller_name,
                "smdo": self.observer_enabled,
                "steps_controlled": int(len(arrays["step"])),
                "resets": self.resets,
                "rate_limited": self.endpoint.rate_limited,
                "rejected_measurements": int(self.control.rejected_measurements),
                "compute_us": percentiles(compute, ("p50", "p99", "max")),  # the control step alone
                "reply_us": percentiles(reply, ("p50", "p99", "max")),  # state arrival to command sent
                "links": {
                    "state": link_summary(self.link),
                    "command_sent": self.endpoint.sent.get("command", 0),
                },
            }
        )
        self.endpoint.close()


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_options(p, CONTROLLER_CLIENT)  # defined in hil.realtime.options, where `hil run` finds them too


def main(argv: list[str] | None = None) -> int:
    return run_node(
        "controller", "hil controller", __doc__.splitlines()[0], add_arguments, ControllerClient, argv
    )


if __name__ == "__main__":
    sys.exit(main())
