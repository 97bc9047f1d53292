"""The controller client: receives STATE, runs FPBSMC + SMDO (or a baseline), sends COMMAND.

It always controls the freshest state: when several states wait in the socket, the older ones
are dropped as *stale*; a state older than the last one used is dropped as *out of order*, the
same step again as a *duplicate*. A state sent after the last one used (a newer sequence number)
with an earlier step means the plant was reset (:class:`hil.io.protocol.StepOrder`): the control
stack and the reference restart.
Across a gap of ``n`` steps the SMDO integrates over ``n h``, so the controller keeps working.

**Gates** (:mod:`hil.core.plausibility`, ``docs/integrity.md``): a measurement that is not finite,
outside the envelope or a jump no body can make since the last accepted one is rejected before the
SMDO sees it (counted; ``measurement_rejected`` events, at most one per simulated second) and not
answered (a reply would carry a step the plant may never have sent); the bridge keeps its last
finite command. A restarted SMDO (its state would have gone non-finite) records ``observer_reset``. A
law that returns a non-finite torque records ``command_nonfinite``: nothing is sent for that step,
and the process exits with code 3 at the end.
The law runs under a deadline (:class:`LawWatch`): its CPU time per step is timed against
``--law-budget-us``, and a step over it is a ``law_overrun``; a law that raises (``law_error``) or
returns a non-finite torque (``command_nonfinite``) gets zero torque for that step and the client
goes on. All are counted; the first of each kind and at most one per second of simulated time are
recorded as events (:mod:`hil.realtime.health`: the overrun degrades the run, the others fail it).
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import threading
import time
from array import array
from resource import RUSAGE_THREAD, getrusage

import numpy as np

from hil.config.scenario import build_actuation, build_control, build_reference, cases, feed_back
from hil.core.actuation import applied_reach
from hil.core.controllers.base import (
    ControlOutput,
    ControlStackLike,
    LawFailure,
    law_exit,
    on_sigint,
)
from hil.core.plants.base import Measurement
from hil.core.plausibility import (
    EventThrottle,
    MeasurementGate,
    MeasurementLimits,
    all_finite,
    command_limit,
    delivered_torque_limit,
)
from hil.core.references import ReferenceSample
from hil.io.protocol import FIELDS, INDEX, ControlCode, Message, MessageType, StepOrder, decode, encode
from hil.realtime.health import EXIT_LOOP_FAILED, EXIT_OK
from hil.realtime.node import (
    Node,
    Terminated,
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

STATE_ROWS = tuple(INDEX[MessageType.STATE][name] for name in ("attitude", "attitude_rate", "applied_torque"))
"""The rows of a STATE's ``values`` the envelope checks on arrival: attitude, rate, applied torque."""
COMMAND_ROWS = tuple(
    INDEX[MessageType.COMMAND][name]
    for name in ("torque", "disturbance_estimate", "reference", "reference_rate", "bound")
)
"""The rows of a COMMAND's ``values``: torque, ``D_hat``, reference, its rate, the bound."""
assert sorted(COMMAND_ROWS) == list(range(len(FIELDS[MessageType.COMMAND])))  # every row, once
NO_BREACH = np.zeros(3)  # the row of a law without a funnel
NO_BREACH.flags.writeable = False


class ControllerGates:
    """The controller's gates and counters: the measurement gate (:class:`MeasurementGate`, its
    limits from the plant's inertia, the scenario's actuator (its torque limit, or its BLDC servos'
    ``K_s`` times their travel, under the bridge's cap) and the disturbance), SMDO restarts, and
    non-finite commands."""

    def __init__(self, scenario) -> None:
        bias = max((abs(f.bias_amplitude_Nm) + abs(f.bias_offset_Nm) for f in scenario.faults), default=0.0)
        servo = scenario.servo  # the scenario's servos deliver at most K_s times their travel
        servo_limit = (
            servo.effectiveness_Nm_per_rad * servo.travel_rad if servo and servo.dynamics == "bldc" else None
        )
        torque = delivered_torque_limit(command_limit(scenario.scenario.torque_limit_Nm, servo_limit), bias)
        noise = scenario.disturbance.std_Nm if scenario.disturbance.kind == "white_noise" else 0.0
        self.limits = MeasurementLimits.for_plant(scenario.plant_inertia(), torque, noise)
        self.measurement = MeasurementGate(self.limits)
        self.rejected = EventThrottle(1.0)
        self.resets = EventThrottle(1.0)
        self.nonfinite = EventThrottle(1.0)
        self.nonfinite_commands = 0

    @staticmethod
    def observer_resets(control) -> int:
        observer = getattr(control, "observer", None)
        return int(getattr(observer, "resets", 0))

    def after_step(self, node: Node, control, before: int, t: float, step: int) -> None:
        restarted = self.observer_resets(control) - before
        if restarted > 0 and self.resets.record(t):  # every restart counted, events rate-limited
            node.event("observer_reset", t, step=step, count=self.resets.count)

    def command_finite(self, node: Node, values: np.ndarray, t: float, step: int) -> bool:
        """A command with a non-finite value is not sent (``command_nonfinite``; exit code 3)."""
        if all_finite(values):
            return True
        self.nonfinite_commands += 1
        if self.nonfinite.record(t):
            bad = [
                name
                for name, row in zip(FIELDS[MessageType.COMMAND], values, strict=True)
                if not np.isfinite(row).all()
            ]
            node.event("command_nonfinite", t, step=step, fields=bad, count=self.nonfinite.count)
        return False

    def report(self) -> dict:
        return {
            "measurement_acceleration_limit_rad_s2": self.limits.acceleration_rad_s2,
            "observer_resets": self.resets.count,
            "commands_nonfinite": self.nonfinite_commands,
        }


def _voluntary_switches() -> int:
    """This thread's voluntary context switches so far (it blocked: a sleep, a lock, I/O)."""
    return getrusage(RUSAGE_THREAD).ru_nvcsw


class LawWatch:
    """The control law's deadline and failures: time each step, count, record rate-limited events.

    The budget is CPU time of this thread (``time.thread_time_ns``): what the law itself spent, not
    the time the host took the CPU away (a host stall is the plant's ``host_stall``). Wall time is
    timed too and reported beside it. A law that blocks (a sleep, a lock, I/O) spends little CPU
    but gives the CPU up by itself: a step whose wall time is over the budget while the thread made
    a voluntary context switch is the law's overrun too (``blocked``), not the host's stall; the
    host's preemptions are involuntary switches.
    """

    EVENT_SPACING_S = 1.0  # at most one event of a kind per second of simulated time, after the first

    def __init__(self, node: Node, name: str, budget_ns: int) -> None:
        self.node, self.name, self.budget_ns = node, name, budget_ns
        self.counts = {"law_overrun": 0, "law_error": 0, "command_nonfinite": 0}
        self.last_event_s: dict[str, float] = {}
        self.cpu_ns = array("q")  # per step, 8 bytes each
        self.wall_ns = array("q")
        self.blocked = 0  # of the overruns: steps in which the law blocked (wall time, not CPU)

    def _count(self, kind: str, t: float, **detail) -> None:
        self.counts[kind] += 1
        last = self.last_event_s.get(kind)
        if last is None or t - last >= self.EVENT_SPACING_S - 1e-9:  # steps of h: 1 s within rounding
            self.last_event_s[kind] = t
            self.node.event(kind, t, controller=self.name, count=self.counts[kind], **detail)

    def step(
        self,
        control: ControlStackLike,
        t: float,
        measurement: Measurement,
        reference: ReferenceSample,
        dt: float,
    ) -> ControlOutput:
        """One step of the control stack, timed; a failing law gets zero torque for this step."""
        switches = _voluntary_switches()
        wall, cpu = time.perf_counter_ns(), time.thread_time_ns()
        try:
            out = control.step(t, measurement, reference, dt)  # a user's law: checked by PluginLaw
        except LawFailure as exc:
            if isinstance(exc.__cause__, Terminated):  # SIGTERM came while the law ran: not its fault
                raise exc.__cause__ from None
            self._count(exc.kind, t, reason=str(exc))
            out = ControlOutput(np.zeros(3))
        except (SystemExit, KeyboardInterrupt, GeneratorExit) as exc:
            # the law's own (a SystemExit, an exit() in it): never an end of the client. A Ctrl-C
            # of the process itself (SIGINT, noted by on_sigint) still ends it.
            if not law_exit(exc):
                raise
            self._count("law_error", t, reason=f"{self.name} raised {type(exc).__name__}: {exc}")
            out = ControlOutput(np.zeros(3))
        cpu = time.thread_time_ns() - cpu
        wall = time.perf_counter_ns() - wall
        self.wall_ns.append(wall)
        self.cpu_ns.append(cpu)
        if cpu > self.budget_ns:
            self._count("law_overrun", t, cpu_us=cpu / 1e3, budget_us=self.budget_ns / 1e3)
        elif wall > self.budget_ns and _voluntary_switches() > switches:  # the law itself waited
            self.blocked += 1
            detail = {"wall_us": wall / 1e3, "cpu_us": cpu / 1e3, "budget_us": self.budget_ns / 1e3}
            self._count("law_overrun", t, blocked=True, **detail)
        return out

    def report(self) -> dict:
        return {
            "controller": self.name,
            "budget_us": self.budget_ns / 1e3,
            "cpu_us": percentiles(np.asarray(self.cpu_ns) / 1e3, ("p50", "p99", "max")),
            "wall_us": percentiles(np.asarray(self.wall_ns) / 1e3, ("p50", "p99", "max")),
            "overruns": self.counts["law_overrun"],
            "overruns_blocked": self.blocked,
            "errors": self.counts["law_error"],
            "nonfinite": self.counts["command_nonfinite"],
        }


def law_budget_ns(args: argparse.Namespace, period_ns: int) -> int:
    """``--law-budget-us``, or half the wall period of a step."""
    return int(args.law_budget_us * 1e3) if args.law_budget_us else period_ns // 2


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
        # under an [actuator] (or --actuation) that is not ideal, the law and the SMDO see the torque
        # the plant applied (STATE's applied_torque), as in process; else the command, as in process
        self.sees_applied = self.scenario.actuator.kind != "ideal"
        # ... and no more than an honest plant can apply: a STATE claiming more is implausible
        self.applied_reach = applied_reach(build_actuation(self.scenario)) if self.sees_applied else math.inf
        self.law = LawWatch(node, self.controller_name, law_budget_ns(args, self.period_ns))
        self.diagnostics: dict[str, tuple[list[int], list[np.ndarray]]] = {}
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
                ("transit_ns", 1),
                ("wake_ns", 1),
                ("turnaround_ns", 1),
            ],
        )
        # the stamps of the pending state (Endpoint.receive_all): its header's send time, its
        # kernel arrival and its read, CLOCK_REALTIME ns; the loop's breakdown per hop
        self.pending_stamps = (0, 0, 0)
        self.silent = False
        self.resets = 0
        self.last_values: np.ndarray | None = None
        self.gates = ControllerGates(self.scenario)

    def handle(self, data: bytes, source) -> None:
        message = self.link.accept(data, {MessageType.STATE, MessageType.CONTROL}, source)
        if message is None:
            return
        if message.kind == MessageType.CONTROL:
            if message.code == ControlCode.STOP:
                self.stop = True
            return
        if not self.within_envelope(message):
            return
        self.last_arrival_ns = time.monotonic_ns()
        self.arrivals.observe(message.step, self.last_arrival_ns)
        if self.pending is not None:
            if StepOrder.supersedes(message, self.pending):
                self.link.discard("stale")  # a newer state is here: the older one is not used
                self.pending = message
                self.pending_stamps = (message.send_time_ns, self.endpoint.arrival_ns, self.endpoint.read_ns)
            else:
                self.link.discard("duplicate" if message.step == self.pending.step else "out_of_order")
            return
        self.pending = message
        self.pending_stamps = (message.send_time_ns, self.endpoint.arrival_ns, self.endpoint.read_ns)

    def reset(self) -> None:
        self.control.reset()
        self.reference.reset()
        self.order.reset()
        self.gates.measurement.reset()
        self.resets += 1
        self.node.event("plant_reset", 0.0)

    def process(self, message: Message, stamps: tuple[int, int, int] = (0, 0, 0)) -> None:
        """Control one state; ``stamps`` are its header's send time, kernel arrival and read (ns)."""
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
        attitude_row, rate_row, applied_row = STATE_ROWS
        state = message.values
        measurement = Measurement(state[attitude_row].copy(), state[rate_row].copy())
        if not self.plausible(message, t, measurement):
            return
        ref = self.reference.sample(t)
        resets = self.gates.observer_resets(self.control)
        if self.sees_applied:
            feed_back(self.control, state[applied_row])
        out = self.law.step(self.control, t, measurement, ref, dt)
        computed = time.perf_counter_ns()
        # the COMMAND's values, row by row (COMMAND_ROWS); the bound -1 for a law without one
        values = np.empty((len(COMMAND_ROWS), 3))
        torque_row, estimate_row, reference_row, reference_rate_row, bound_row = COMMAND_ROWS
        values[torque_row] = out.torque
        values[estimate_row] = out.disturbance_estimate
        values[reference_row] = ref.attitude
        values[reference_rate_row] = ref.rate
        values[bound_row] = -1.0 if out.bound is None else out.bound
        bound = values[bound_row]
        if not self.gates.command_finite(self.node, values, t, step):
            self.gates.after_step(self.node, self.control, resets, t, step)
            self.order.use(message)
            return
        self.endpoint.send(
            "command", self.bridge, MessageType.COMMAND, step, message.sim_time_ns, values=values
        )
        sent, (state_sent, arrival, read) = self.endpoint.send_ns, stamps
        # the bridge shares this CPU in real time (the launcher's cpu_plan): let it take the command
        # now; this step's logging waits (a yield with nothing else to run returns at once)
        os.sched_yield()
        self.gates.after_step(self.node, self.control, resets, t, step)  # SMDO restarts: after the send
        self.last_values = values
        breached = NO_BREACH if out.breached is None else out.breached  # the row log takes it as 0 / 1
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
            arrival - state_sent,  # the state's transit: the plant's send to the kernel's arrival
            read - arrival,  # this process's wake-up: the arrival to the read
            sent - read,  # the read to the command's send (decode, gates, the law, encode)
        )
        self.keep_diagnostics(step, out)
        self.order.use(message)

    def within_envelope(self, message: Message) -> bool:
        """The gate's first half, on arrival: a STATE outside the physical envelope (non-finite, an
        attitude or rate no body reaches; under an actuation that is not ideal, an applied torque
        beyond what it can apply, :func:`hil.core.actuation.applied_reach`) is rejected as
        ``implausible`` before it can supersede a real state waiting to be used; it is never
        answered and moves no window."""
        if message.kind != MessageType.STATE:
            return True
        # the attitude and rate bounds, then the applied torque: the law and the SMDO would take
        # it as applied (one compiled call on the state's values)
        reason = self.gates.measurement.state_problem(message.values, STATE_ROWS, self.applied_reach)
        if reason is None:
            return True
        self.link.refuse(message, "implausible", reason)
        t = message.step * self.h
        if self.gates.rejected.record(t):  # every one counted, events rate-limited
            self.node.event(
                "measurement_rejected",
                t,
                step=int(message.step),
                reason=reason,
                count=self.gates.rejected.count,
            )
        return False

    def plausible(self, message: Message, t: float, measurement: Measurement) -> bool:
        """The measurement gate, before the SMDO sees anything: a measurement that jumps further than
        any body can since the last accepted one is not used (the next step's dt spans it), and not
        answered: a reply would carry a step the plant may never have sent (a forger's)."""
        reason = self.gates.measurement.check(t, measurement.attitude, measurement.attitude_rate)
        if reason is None:
            return True
        rejected = self.gates.rejected
        if rejected.record(t):
            self.node.event(
                "measurement_rejected", t, step=int(message.step), reason=reason, count=rejected.count
            )
        return False

    def keep_diagnostics(self, step: int, out: ControlOutput) -> None:
        """The law's diagnostics of this step (``ControlOutput.diagnostics``), for the controller's
        log: ``diagnostic_NAME`` (steps, n) and ``diagnostic_NAME_step`` in ``controller.npz``."""
        diagnostics = self.diagnostics
        for name, value in out.diagnostics.items():
            kept = diagnostics.get(name)
            if kept is None:
                kept = diagnostics[name] = ([], [])
            kept[0].append(step)
            value = np.asarray(value, dtype=float)
            kept[1].append(value if value.ndim == 1 else value.ravel())

    def diagnostic_arrays(self) -> dict[str, np.ndarray]:
        arrays = {}
        for name, (steps, values) in self.diagnostics.items():
            if len({v.shape for v in values}) != 1:
                self.node.log.warning("diagnostic %r changed its size during the run: not saved", name)
                continue
            arrays[f"diagnostic_{name}"] = np.stack(values)
            arrays[f"diagnostic_{name}_step"] = np.asarray(steps, dtype=np.int64)
        return arrays

    def main(self) -> int:
        if threading.current_thread() is threading.main_thread():
            # SIGINT ends the client, even inside the law; the law's own KeyboardInterrupt is its failure
            signal.signal(signal.SIGINT, on_sigint)
        self.warm_up()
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
                stamps = self.pending_stamps
                last_arrival = time.monotonic()
                started = True
                if self.silent:
                    self.silent = False
                    self.node.event("plant_recovered", message.step * self.h)
                self.process(message, stamps)
                continue
            silent_for = time.monotonic() - last_arrival
            if started and not self.silent and silent_for > timeout_s:
                self.silent = True
                self.node.event(
                    "plant_silent", max(self.order.last_step, 0) * self.h, silent_ms=silent_for * 1e3
                )
            # give up: a clean stop, a failed loop (before the first state, the others may still start)
            if silent_for > (self.args.exit_after_s if started else self.args.start_timeout_s):
                self.node.event(
                    "peer_lost", max(self.order.last_step, 0) * self.h, silent_s=silent_for,
                    reason="no state from the plant",
                )  # fmt: skip
                break
        self.endpoint.receive_all(self.handle)
        self.finish()
        return EXIT_LOOP_FAILED if self.gates.nonfinite_commands else EXIT_OK

    def warm_up(self) -> None:
        """The first-call costs, paid before the loop (then reset): the gates' compiled checks on a
        decoded STATE (the arrays the loop gets), the control stack. A law that fails here fails in
        the loop too, where it is counted: not here."""
        state = decode(
            encode(MessageType.STATE, 0, 0, 0, values=np.zeros((len(FIELDS[MessageType.STATE]), 3)))
        )
        self.gates.measurement.state_problem(state.values, STATE_ROWS, self.applied_reach)
        self.gates.measurement.check(0.0, state.field("attitude").copy(), state.field("attitude_rate").copy())
        self.gates.measurement.reset()
        all_finite(np.zeros((len(COMMAND_ROWS), 3)))
        try:
            self.control.step(0.0, Measurement(np.zeros(3), np.zeros(3)), self.reference.sample(0.0), self.h)
        except LawFailure:
            pass
        except (SystemExit, KeyboardInterrupt, GeneratorExit) as exc:
            if not law_exit(exc):
                raise
        self.control.reset()

    def finish(self) -> None:
        self.node.report["rss_mb_before_save"] = rss_mb()
        arrays = self.records.read()
        arrays["step"] = arrays["step"].astype(np.int64)
        arrays["breached"] = arrays["breached"] > 0.5
        self.node.save_arrays(**arrays, **self.diagnostic_arrays())
        compute = arrays["compute_ns"] * 1e-3 if len(arrays["compute_ns"]) else np.array([])
        reply = arrays["reply_ns"] * 1e-3 if len(arrays["reply_ns"]) else np.array([])
        self.node.report.update(
            {
                "controller": self.controller_name,
                "smdo": self.observer_enabled,
                "steps_controlled": int(len(arrays["step"])),
                "resets": self.resets,
                "rate_limited": self.endpoint.rate_limited,
                "truncated": self.endpoint.truncated,
                "rejected_measurements": int(self.control.rejected_measurements) + self.gates.rejected.count,
                **self.gates.report(),
                "compute_us": percentiles(compute, ("p50", "p99", "max")),  # the control step alone
                "law": self.law.report(),  # the law's CPU and wall time per step, overruns, failures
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
