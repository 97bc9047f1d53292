"""The plant server: steps the 9-DOF (or second-order) plant in real time or in lockstep over UDP.

Per step ``k`` (``t_k = k h``):

1. wait for the step's deadline ``t0 + k h`` (real time) while handling arriving datagrams;
2. send ``STATE(k)``: the measurement and ground truth, to the controller;
3. real time: apply the latest delivered torque that has arrived (normally computed from state
   ``k-1``). Lockstep: wait for ``DELIVERED(k)`` and apply it, resending the state when it is
   slow (as ArduPilot's SITL does);
4. draw ``tau_d`` and advance the plant one RK4 step under ``tau_c + tau_d``.

**Overruns** (Simulink Real-Time / dSPACE style): step ``k`` overruns when its work ends after
``t_{k+1}``. The policy is ``catch_up`` (run late steps back to back until on schedule again),
``skip`` (move the schedule past the missed deadlines; simulated time then lags wall time, and
the skipped periods are counted) or ``stop`` (halt when the count reaches ``max_overruns``).

**Watchdog**: when no delivered torque has arrived for ``watchdog_ms``, the plant applies its
failsafe (``hold`` the last torque or ``zero``) and records an event; a later arrival records the
recovery. Lockstep misses (no reply within ``lockstep_timeout_s``) apply the failsafe for that step.

**Gates** (:mod:`hil.core.plausibility`, ``docs/integrity.md``): a delivered torque that is not
finite or beyond what the actuator chain can deliver is refused (counted; ``torque_rejected``
events, at most one per simulated second); the failsafe is applied until a good one arrives. The
time in failsafe (watchdog, missed frames, refused torques) is reported, per step in the arrays
(``failsafe``) and in total; one stretch longer than ``--failsafe-limit-ms`` records
``failsafe_limit``. The state is checked after every step: non-finite or outside the envelope
stops the run (``state_nonfinite`` / ``state_out_of_envelope``, exit code 3) after telling the
peers to stop and writing the report.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Any

import numpy as np

from hil.config.scenario import PlantActuation, build_disturbance, build_plant
from hil.core.plants.nine_dof import NineDofPlant
from hil.core.plants.nine_dof_kernel import ATTITUDE_B, ATTITUDE_P, RATE_B, RATE_P, VELOCITY
from hil.core.plausibility import (
    ENVELOPE,
    EventThrottle,
    command_limit,
    delivered_torque_limit,
    state_violation,
    torque_violation,
)
from hil.io.protocol import FIELDS, INDEX, ControlCode, Message, MessageType
from hil.realtime.health import EXIT_LOOP_FAILED, EXIT_OK
from hil.realtime.node import (
    Node,
    link_summary,
    node_endpoint,
    node_scenario,
    row_log,
    rss_mb,
    run_node,
)
from hil.realtime.options import PLANT, add_options
from hil.realtime.timing import percentiles, torque_age_ms, wall_period_ns
from hil.realtime.transport import parse_address

STATE_ROWS = len(FIELDS[MessageType.STATE])
STEADY_FROM = 1000
"""Lockstep's steady state starts at this step: the figures ``lockstep_steady`` exclude start-up
(the first steps' page faults, caches and the peers' own warm-up)."""
DISTURBANCE_ROW = INDEX[MessageType.STATE]["disturbance"]
APPLIED_ROW = INDEX[MessageType.STATE]["applied_torque"]
DELIVERED_ROW = INDEX[MessageType.DELIVERED]["delivered"]
LIMITS = np.array([ENVELOPE.attitude_rad, ENVELOPE.rate_rad_s, ENVELOPE.speed_m_s])
"""The envelope's limits as the plants' compiled check takes them (``Plant.advance_checked``)."""
TIMING_ROW, COUNTERS_ROW = INDEX[MessageType.TIMING]["timing"], INDEX[MessageType.TIMING]["counters"]
BRAKES_ROW = INDEX[MessageType.TIMING]["brakes"]
ACCEPTED = frozenset({MessageType.DELIVERED, MessageType.CONTROL})  # what the plant's port takes


def state_payload(plant, tau_d: np.ndarray, applied: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """The STATE layout's values (hil.io.protocol.FIELDS) for either plant model, into ``out``
    ((rows, 3), or a new array): the plant's :data:`~hil.core.plants.base.REPORT` rows (one compiled
    call, ``Plant.report``), then ``tau_d`` and ``applied``, the torque the plant's actuation applied
    over the step that ended at this state."""
    values = np.empty((STATE_ROWS, 3)) if out is None else out
    plant.report(values)
    values[DISTURBANCE_ROW] = tau_d
    values[APPLIED_ROW] = applied
    return values


def brake_deflections(plant, actuation: PlantActuation, out: np.ndarray) -> None:
    """The TIMING layout's ``brakes`` into ``out``: left, right and right minus left, held over the
    coming step.

    The 9-DOF plant's own deflections (trim without brake actuation); the second-order plant's are
    those of its brake actuation stage (zeros without one)."""
    if isinstance(plant, NineDofPlant):
        left, right = plant.brakes
    elif actuation.kind == "brakes":
        left, right = actuation.state[0]["brakes"]
    else:
        left = right = 0.0
    out[0], out[1], out[2] = left, right, right - left


def actuation_report(actuation: PlantActuation, applied: np.ndarray, brakes: np.ndarray, h: float) -> dict:
    """The actuation of a run: its kind, the peak applied torque, the steps on which it fell short
    of the delivered torque, and the brakes' travel and fastest rate (from the logged deflections)."""
    rate = np.abs(np.diff(brakes[:, :2], axis=0)) / h if len(brakes) > 1 else np.zeros((0, 2))
    return {
        "kind": actuation.kind,
        "peak_applied_torque_Nm": float(np.abs(applied).max()) if len(applied) else 0.0,
        "saturated_steps": int(actuation.state[0]["saturated_steps"]),
        "brakes_min": float(brakes[:, :2].min()) if len(brakes) else None,
        "brakes_max": float(brakes[:, :2].max()) if len(brakes) else None,
        "brake_rate_max_per_s": float(rate.max()) if rate.size else 0.0,
        "max_deflection": float(actuation.params[0]["max_deflection"]),
        "deflection_rate_per_s": float(actuation.params[0]["deflection_rate"]),
    }


def warm_actuation(plant, actuation: PlantActuation, h: float) -> dict[str, int]:
    """Run one step as the loop does (the STATE payload, the actuation stage, the plant's checked
    step, on arrays of the loop's own types), then reset the plant and the stage: numba loads (or,
    with a cold cache, compiles) their kernels now, before READY, not in the first step. Returns
    the compiled signatures of each kernel the step calls (none may be 0)."""
    from hil.core import actuation as stage
    from hil.core.plants import nine_dof_kernel, second_order

    truth = np.zeros((2, STATE_ROWS, 3))  # as PlantServer.truth: the payload is written in place
    state_payload(plant, np.zeros(3), np.zeros(3), truth[0])
    torque = actuation.torque(np.zeros(3))
    plant.advance_checked(torque, truth[0, DISTURBANCE_ROW], h, LIMITS)
    plant.reset()
    actuation.reset()
    kernels: dict[str, Any] = {}
    if actuation.kind != "ideal":  # the ideal stage passes the torque through: no kernel
        kernels["actuation_step"] = stage.actuation_step
    model = nine_dof_kernel if isinstance(plant, NineDofPlant) else second_order
    kernels["report_into"] = model.report_into
    kernels["advance_checked"] = model.advance_checked
    if isinstance(plant, NineDofPlant) and actuation.kind == "brakes":
        kernels["brake_effectiveness"] = stage.brake_effectiveness
    return {name: len(kernel.signatures) for name, kernel in kernels.items()}


class PlantGates:
    """The plant's limits and its failsafe accounting (:mod:`hil.core.plausibility`).

    The delivered-torque limit: the command limit (``--torque-limit-Nm``, the scenario's
    ``torque_limit_Nm``, at most the bridge's 1e8 N m cap) at full efficiency plus the schedule's
    largest fault bias, with 10 % margin (:func:`delivered_torque_limit`)."""

    def __init__(self, scenario, args: argparse.Namespace, h: float) -> None:
        limit = command_limit(args.torque_limit_Nm, scenario.scenario.torque_limit_Nm)
        bias = max((abs(f.bias_amplitude_Nm) + abs(f.bias_offset_Nm) for f in scenario.faults), default=0.0)
        self.torque_limit = delivered_torque_limit(limit, bias)
        self.refused = EventThrottle(1.0)
        self.h = h
        self.limit_steps = args.failsafe_limit_ms / 1e3 / h
        self.steps = 0  # steps in failsafe, all stretches
        self.stretch_steps = 0  # the current stretch
        self.longest_steps = 0
        self.over_limit = 0  # stretches longer than the limit
        self.state_failure: str | None = None

    def failsafe_step(self, failsafe: bool) -> bool:
        """Count one step; True when this step makes the first stretch longer than the limit."""
        if not failsafe:
            self.stretch_steps = 0
            return False
        self.steps += 1
        self.stretch_steps += 1
        self.longest_steps = max(self.longest_steps, self.stretch_steps)
        crossed = self.stretch_steps > self.limit_steps >= self.stretch_steps - 1
        if crossed:
            self.over_limit += 1
        return crossed and self.over_limit == 1

    def report(self) -> dict:
        return {
            "torque_limit_Nm": self.torque_limit,
            "torque_rejected": self.refused.count,
            "failsafe_s": self.steps * self.h,
            "failsafe_longest_s": self.longest_steps * self.h,
            "failsafe_limit_s": self.limit_steps * self.h,
            "failsafe_over_limit": self.over_limit,
            "state_failure": self.state_failure,
        }


class PlantServer:
    def __init__(self, args: argparse.Namespace, node: Node) -> None:
        self.args, self.node = args, node
        self.scenario, self.h = node_scenario(args)
        self.steps = int(round(self.scenario.scenario.duration_s / self.h))
        self.plant = build_plant(self.scenario, args.plant_model)
        self.actuation = PlantActuation(self.scenario, self.plant, self.h)  # the scenario's [actuator]
        self.disturbance = build_disturbance(self.scenario)
        self.endpoint = node_endpoint(args, "plant", node)
        self.controller = parse_address(args.controller)
        self.notify = [parse_address(a) for a in args.notify]
        self.period_ns = wall_period_ns(self.h, args, {"--watchdog-ms": args.watchdog_ms})
        # ring buffers of the recent steps (replies may come a few steps late); every finished
        # step goes to a row log on disk, so memory stays flat however long the run
        n = self.R = 8192
        self.sent_ns = np.zeros(n, dtype=np.int64)
        self.sent_wall_ns = np.zeros(n, dtype=np.int64)  # the state's header send_time_ns (breakdown)
        self.lateness_ns = np.full(n, np.nan)
        self.execution_ns = np.full(n, np.nan)
        self.loop_latency_ns = np.full(n, np.nan)
        self.applied = np.zeros((n, 3))
        self.applied_step = np.full(n, -1, dtype=np.int64)
        self.brakes_log = np.zeros((n, 3))  # left, right, right - left (brake_deflections)
        self.last_applied = np.zeros(3)  # the torque the actuation applied over the last step
        self.truth = np.zeros((n, STATE_ROWS, 3))
        out = node.out
        self.rows = row_log(
            out,
            "plant",
            [
                ("step", 1),
                ("applied", 3),
                ("applied_step", 1),
                ("disturbance", 3),
                ("brakes", 3),
                ("truth", 3 * STATE_ROWS),
                ("lateness_ns", 1),
                ("execution_ns", 1),
                ("failsafe", 1),
            ],
        )
        # per delivered torque used: the loop latency, and the breakdown's stamps (CLOCK_REALTIME ns,
        # Endpoint.receive_all): its transit from the bridge, this process's wake-up, and the state's
        # send to this read
        self.replies = row_log(
            out,
            "plant-replies",
            [("step", 1), ("loop_latency_ns", 1), ("transit_ns", 1), ("wake_ns", 1), ("wall_loop_ns", 1)],
        )
        self.link = self.endpoint.link("delivered")
        self.started = args.autostart
        self.paused = False
        self.single_steps = 0
        self.stop_requested = False
        self.reset_requested = False
        self.latest_step = -1
        self.latest_torque = np.zeros(3)
        self.last_arrival_ns = 0
        self.in_failsafe = False
        self.overruns = 0
        self.skipped = 0
        self.missed_frames = 0
        self.resent = 0
        self.k = 0
        self.gates = PlantGates(self.scenario, args, self.h)
        self.latest_refused = False  # the newest delivered torque was refused: failsafe until the next
        self.failsafe_log = np.zeros(n, dtype=bool)
        self.timing_values = np.zeros((len(FIELDS[MessageType.TIMING]), 3))  # each step's TIMING, reused
        self.overrun_stop = False  # --overrun-policy stop reached --max-overruns
        # lockstep's steady state: each step's wall time (start to start) from STEADY_FROM on
        self.step_wall_ns = np.full(n, np.nan)
        self.steady: tuple[int, int] | None = None  # (step, monotonic ns) when STEADY_FROM began
        self.steady_end: tuple[int, int] | None = None  # (steps done, monotonic ns) at the loop's end

    # --- datagrams --------------------------------------------------------------------------
    def handle(self, data: bytes, source) -> None:
        link = self.link
        message = link.accept(data, ACCEPTED, source)
        if message is None:
            return
        if message.kind == MessageType.CONTROL:
            self.control(message)
            return
        now = time.monotonic_ns()
        step = message.step
        if step >= self.k + 1 or step >= self.steps:
            link.discard("out_of_order")  # a reply from before a reset (max_step bounds the rest)
            return
        if step <= self.latest_step:
            link.discard("duplicate" if step == self.latest_step else "out_of_order")
            return
        link.use(message)
        delivered = message.values[DELIVERED_ROW]  # type: ignore[index]  # a DELIVERED has values
        if self.refuse_torque(message, delivered):
            return
        self.latest_step = step
        self.latest_torque = delivered.copy()  # the message's values are not ours to keep
        self.last_arrival_ns = now
        i = step % self.R
        latency = now - self.sent_ns[i]
        self.loop_latency_ns[i] = latency
        endpoint = self.endpoint
        read_ns, arrival_ns = endpoint.read_ns, endpoint.arrival_ns
        self.replies.append(
            step,
            latency,
            arrival_ns - message.send_time_ns,
            read_ns - arrival_ns,
            read_ns - self.sent_wall_ns[i],
        )
        if self.in_failsafe:
            self.in_failsafe = False
            self.node.event("watchdog_recovered", self.k * self.h, step=int(message.step))

    def control(self, message: Message) -> None:
        code = message.code
        self.node.log.info("control %s", code.name)
        if code == ControlCode.START:
            self.started = True
        elif code == ControlCode.PAUSE:
            self.paused = True
        elif code == ControlCode.RESUME:
            self.paused = False
        elif code == ControlCode.SINGLE_STEP:
            self.single_steps += 1
        elif code == ControlCode.RESET:
            self.reset_requested = True
        elif code == ControlCode.STOP:
            self.stop_requested = True

    # --- one step -----------------------------------------------------------------------------
    def send_state(self, k: int) -> None:
        """STATE(k): the payload written straight into the ring's ``truth`` row of step ``k``."""
        i = k % self.R
        values = state_payload(
            self.plant, self.disturbance.sample(k * self.h), self.last_applied, self.truth[i]
        )
        self.sent_ns[i] = time.monotonic_ns()
        self.link.max_step = k  # from now on a DELIVERED for step k may be taken, never before
        endpoint = self.endpoint
        endpoint.send(
            "state", self.controller, MessageType.STATE, k, int(round(k * self.h * 1e9)), values=values
        )
        self.sent_wall_ns[i] = endpoint.send_ns

    def refuse_torque(self, message: Message, delivered: np.ndarray) -> bool:
        """The delivered-torque gate on the message's ``delivered`` field: a refused torque still
        answers its step (the failsafe is applied for it) but never reaches the plant."""
        reason = torque_violation(delivered, self.gates.torque_limit)
        self.latest_refused = reason is not None
        if reason is None:
            return False
        self.latest_step = message.step
        gates = self.gates
        if gates.refused.record(self.k * self.h):
            self.node.event(
                "torque_rejected",
                self.k * self.h,
                step=int(message.step),
                reason=reason,
                limit_Nm=gates.torque_limit,
                count=gates.refused.count,
            )
        return True

    def chosen_torque(self) -> tuple[np.ndarray, bool]:
        """The torque to apply now, and whether it is the failsafe (watchdog or a refused torque)."""
        if self.in_failsafe or self.latest_refused:
            return self.failsafe_torque(), True
        return self.latest_torque, False

    def advance(self, k: int, torque: np.ndarray, from_step: int, failsafe: bool = False) -> None:
        """Step ``k``: the actuation of ``torque``, the step under it and ``tau_d`` (the STATE's), and
        the envelope check of the new state, the last two in one compiled call
        (``Plant.advance_checked``); a state outside the envelope goes to :meth:`check_state`."""
        i = k % self.R
        tau_d = self.truth[i, DISTURBANCE_ROW]
        torque = self.actuation.torque(torque)
        self.applied[i] = torque
        self.last_applied = torque
        brake_deflections(self.plant, self.actuation, self.brakes_log[i])
        self.applied_step[i] = from_step
        self.failsafe_log[i] = failsafe
        if self.gates.failsafe_step(failsafe):
            self.node.event(
                "failsafe_limit",
                k * self.h,
                step=k,
                stretch_ms=self.gates.stretch_steps * self.h * 1e3,
                limit_ms=self.args.failsafe_limit_ms,
            )
        if self.plant.advance_checked(torque, tau_d, self.h, LIMITS):
            self.check_state(k)

    def check_state(self, k: int) -> None:
        """The plant's own state after the step: non-finite or out of the envelope stops the run
        (the event says what and by how much). ``advance`` calls it when its compiled check (the
        same :func:`~hil.core.plausibility.state_code`) found the state outside the envelope."""
        x = self.plant.state
        velocity = None
        if isinstance(self.plant, NineDofPlant):
            # both bodies' Euler angles, and both bodies' rates: adjacent in the state (views)
            attitude, rate = x[ATTITUDE_P : ATTITUDE_B + 3], x[RATE_P : RATE_B + 3]
            velocity = x[VELOCITY : VELOCITY + 3]
        else:
            attitude, rate = x[:3], x[3:6]
        violation = state_violation(attitude, rate, velocity, ENVELOPE)
        if violation is None:
            return
        self.gates.state_failure = violation
        self.stop_requested = True

        def largest(values: np.ndarray) -> float:  # of the finite values (JSON has no NaN)
            finite = np.abs(values[np.isfinite(values)])
            return float(finite.max()) if finite.size else 0.0

        self.node.event(
            violation,
            (k + 1) * self.h,
            step=k,
            nonfinite_values=int((~np.isfinite(x)).sum()),
            attitude_abs_max_rad=largest(attitude),
            rate_abs_max_rad_s=largest(rate),
            speed_m_s=largest(np.array([np.linalg.norm(velocity)])) if velocity is not None else 0.0,
            envelope={
                "attitude_rad": ENVELOPE.attitude_rad,
                "rate_rad_s": ENVELOPE.rate_rad_s,
                "speed_m_s": ENVELOPE.speed_m_s,
            },
        )

    def log_step(self, k: int) -> None:
        i = k % self.R
        self.rows.append(
            k,
            self.applied[i],
            self.applied_step[i],
            self.truth[i, DISTURBANCE_ROW],
            self.brakes_log[i],
            self.truth[i],
            self.lateness_ns[i],
            self.execution_ns[i],
            self.failsafe_log[i],
        )

    def send_timing(self, k: int) -> None:
        self.log_step(k)
        if self.endpoint.copy_to is None:
            return
        last = self.latest_step
        i = k % self.R
        # the TIMING layout's rows, written in place (-1 where there is no figure)
        timing = (
            self.lateness_ns[i] / 1e3,
            self.execution_ns[i] / 1e3,
            self.loop_latency_ns[last % self.R] / 1e3 if last >= 0 else -1.0,
        )
        values = self.timing_values
        values[TIMING_ROW] = [v if math.isfinite(v) else -1.0 for v in timing]
        values[COUNTERS_ROW] = (self.overruns, self.missed_frames, 1.0 if self.in_failsafe else 0.0)
        values[BRAKES_ROW] = self.brakes_log[i]
        self.endpoint.telemetry(MessageType.TIMING, k, int(round(k * self.h * 1e9)), values)

    def failsafe_torque(self) -> np.ndarray:
        return np.zeros(3) if self.args.failsafe == "zero" else self.latest_torque

    def watchdog(self, now: int) -> None:
        silent = now - self.last_arrival_ns
        if not self.in_failsafe and silent > self.args.watchdog_ms * 1e6:
            self.in_failsafe = True
            self.node.event(
                "watchdog", self.k * self.h, silent_ms=silent / 1e6, failsafe=self.args.failsafe, step=self.k
            )

    def do_reset(self) -> None:
        self.plant.reset()
        self.actuation.reset()
        self.disturbance.reset()
        self.node.event("reset", self.k * self.h, step=self.k)
        self.k = 0
        self.latest_step = -1
        self.latest_torque = np.zeros(3)
        self.last_applied = np.zeros(3)
        self.latest_refused = False
        self.gates.stretch_steps = 0
        self.reset_requested = False

    # --- loops --------------------------------------------------------------------------------
    def wait_for_start(self) -> None:
        while not (self.started or self.stop_requested):
            if self.endpoint.wait_readable(0.05):
                self.endpoint.receive_all(self.handle)

    def run_realtime(self) -> None:
        clock = time.monotonic_ns
        spin = int(self.args.spin_margin_us * 1000)
        t0 = clock() + self.period_ns
        offset = 0
        self.last_arrival_ns = t0
        while self.k < self.steps and not self.stop_requested:
            k = self.k
            if self.paused and self.single_steps == 0:
                pause_start = clock()
                while self.paused and self.single_steps == 0 and not self.stop_requested:
                    if self.endpoint.wait_readable(0.01):
                        self.endpoint.receive_all(self.handle)
                offset += clock() - pause_start  # resume on a fresh schedule, no burst
                self.last_arrival_ns = clock()
                continue
            if self.paused:
                self.single_steps -= 1
            deadline = t0 + k * self.period_ns + offset
            self.endpoint.wait_until(deadline, self.handle, self.args.timer, spin)
            start = clock()
            if self.reset_requested:
                self.do_reset()
                t0, offset = start + self.period_ns, 0
                continue
            self.lateness_ns[k % self.R] = start - deadline
            self.watchdog(start)
            self.send_state(k)
            torque, failsafe = self.chosen_torque()
            self.advance(k, torque, self.latest_step, failsafe)
            end = clock()
            self.execution_ns[k % self.R] = end - start
            self.send_timing(k)
            next_deadline = deadline + self.period_ns
            if end > next_deadline:
                self.overruns += 1
                if self.args.overrun_policy == "skip":
                    missed = (end - next_deadline) // self.period_ns + 1
                    offset += missed * self.period_ns
                    self.skipped += int(missed)
                elif self.args.overrun_policy == "stop" and self.overruns >= self.args.max_overruns:
                    # a clean stop: this step is done and logged; the report says why (exit 3)
                    self.node.event("overrun_limit", (k + 1) * self.h, overruns=self.overruns, step=k)
                    self.overrun_stop = True
                    self.stop_requested = True
            self.k += 1

    def run_lockstep(self) -> None:
        clock = time.monotonic_ns
        timeout_ns = int(self.args.lockstep_timeout_s * 1e9)
        resend_ns = int(self.args.resend_s * 1e9)
        dead_ns = int(self.args.peer_dead_s * 1e9)
        wait_s = min(resend_ns, timeout_ns) / 1e9 / 4  # a wait for the reply: a quarter of the shorter
        endpoint, handle, R = self.endpoint, self.handle, self.R
        self.last_arrival_ns = clock()
        previous_start = 0
        while self.k < self.steps and not self.stop_requested:
            k = self.k
            while self.paused and self.single_steps == 0 and not self.stop_requested:
                if self.endpoint.wait_readable(0.01):
                    self.endpoint.receive_all(self.handle)
            if self.paused:
                self.single_steps -= 1
            if self.reset_requested:
                self.do_reset()
                continue
            start = clock()
            if k == STEADY_FROM or (self.steady is None and k > STEADY_FROM):
                self.steady = (k, start)
            elif self.steady is not None and previous_start:
                self.step_wall_ns[k % R] = start - previous_start
            previous_start = start
            self.send_state(k)
            last_send = start
            while self.latest_step < k and not self.stop_requested and not self.reset_requested:
                now = clock()
                if now - start > timeout_ns:
                    break
                if now - last_send > resend_ns:
                    endpoint.send(
                        "state",
                        self.controller,
                        MessageType.STATE,
                        k,
                        int(round(k * self.h * 1e9)),
                        values=self.truth[k % R],
                    )
                    self.resent += 1
                    last_send = now
                if endpoint.wait_readable(wait_s):
                    endpoint.receive_all(handle)
            if self.reset_requested or self.stop_requested:
                continue
            if self.latest_step == k:
                torque, failsafe = self.chosen_torque()
                self.advance(k, torque, k, failsafe)
            else:
                self.missed_frames += 1
                self.node.event("missed_frame", k * self.h, step=k, failsafe=self.args.failsafe)
                if clock() - self.last_arrival_ns > dead_ns:  # give up: a clean stop, a failed loop
                    self.node.event(
                        "peer_lost", k * self.h, step=k, silent_s=self.args.peer_dead_s,
                        reason="no delivered torque: bridge or controller dead",
                    )  # fmt: skip
                    self.stop_requested = True
                    break
                self.advance(k, self.failsafe_torque(), -1, True)
            self.execution_ns[k % R] = clock() - start
            self.send_timing(k)
            self.k += 1
        if self.steady is not None:
            self.steady_end = (self.k, clock())

    def finish(self) -> None:
        """Drain the last replies, tell the peers to stop, write the report."""
        end = time.monotonic() + 0.05
        while time.monotonic() < end:
            if self.endpoint.wait_readable(0.01):
                self.endpoint.receive_all(self.handle)
        for address in self.notify:
            self.endpoint.send(
                "control",
                address,
                MessageType.CONTROL,
                self.k,
                int(round(self.k * self.h * 1e9)),
                code=ControlCode.STOP,
            )
        n = self.k
        us = 1e-3
        self.node.report["rss_mb_before_save"] = rss_mb()
        rows = self.rows.read()
        replies = self.replies.read()
        # after a reset, later rows overwrite earlier ones of the same step: keep the last run
        last = {int(step): i for i, step in enumerate(rows["step"])}
        order = np.array([last[k] for k in range(n) if k in last], dtype=int)
        rows = {name: values[order] for name, values in rows.items()}
        hops = {
            name: np.full(n, np.nan) for name in ("loop_latency_ns", "transit_ns", "wake_ns", "wall_loop_ns")
        }
        steps = replies["step"].astype(int)
        inside = (steps >= 0) & (steps < n)
        for name, values in hops.items():
            values[steps[inside]] = replies[name][inside]  # the last reply of a step (after a reset)
        loop = hops["loop_latency_ns"]
        lateness, execution = rows["lateness_ns"], rows["execution_ns"]
        applied_step = rows["applied_step"].astype(np.int64)
        self.node.report.update(
            {
                "mode": self.args.mode,
                "rate_hz": 1.0 / self.h,
                "time_scale": float(self.args.time_scale) if self.args.mode == "realtime" else None,
                "plant_model": self.args.plant_model or self.scenario.plant.model,
                "steps": int(n),
                "steps_planned": int(self.steps),
                "overruns": int(self.overruns),
                "rate_limited": self.endpoint.rate_limited,
                "truncated": self.endpoint.truncated,
                "skipped_periods": int(self.skipped),
                "overrun_policy": self.args.overrun_policy,
                "timer": self.args.timer,
                "missed_frames": int(self.missed_frames),
                "state_resent": int(self.resent),
                **self.gates.report(),
                "lateness_us": percentiles(lateness * us),
                # drift between simulated and wall time: the last step's start against its deadline,
                # and the smallest lateness of the last 1000 steps (a drift moves even the best step;
                # a stall of the host does not)
                "final_lateness_us": float(lateness[-1] * us) if len(lateness) else None,
                "drift_us": float(np.nanmin(lateness[-1000:]) * us) if np.isfinite(lateness).any() else None,
                "execution_us": percentiles(execution * us, ("p50", "p99", "max")),
                "loop_latency_us": percentiles(loop * us, ("p50", "p99", "max")),
                # how old the applied torque was (this step minus the step it was computed for): a
                # stall of the controller or the bridge shows here, not in the loop latency, since
                # the controller answers only the newest state after it (NaN before the first torque)
                "torque_age_ms": percentiles(torque_age_ms(applied_step, self.h), ("p50", "p99", "max")),
                "actuation": actuation_report(self.actuation, rows["applied"], rows["brakes"], self.h),
                "applied_from_same_step": float(np.mean(applied_step == np.arange(len(applied_step))))
                if len(applied_step)
                else None,
                "overrun_stop": self.overrun_stop,
                "lockstep_steady": self.steady_figures(),
                "links": {
                    "delivered": link_summary(self.link),
                    "state_sent": self.endpoint.sent.get("state", 0),
                },
            }
        )
        self.node.save_arrays(
            step=np.arange(len(applied_step)),
            applied=rows["applied"],
            applied_step=applied_step,
            disturbance=rows["disturbance"],
            brakes=rows["brakes"],
            truth=rows["truth"].reshape(-1, STATE_ROWS, 3),
            lateness_ns=lateness,
            execution_ns=execution,
            loop_latency_ns=loop[: len(applied_step)],
            delivered_transit_ns=hops["transit_ns"][: len(applied_step)],
            plant_wake_ns=hops["wake_ns"][: len(applied_step)],
            wall_loop_ns=hops["wall_loop_ns"][: len(applied_step)],
            failsafe=rows["failsafe"] > 0.5,
        )

    def steady_figures(self) -> dict | None:
        """Lockstep from step :data:`STEADY_FROM` to the end: simulated seconds per wall second, and
        each step's wall time (start to start; the last ``R`` steps) p50/p99 in us."""
        if self.steady is None or self.steady_end is None or self.steady_end[0] <= self.steady[0]:
            return None
        steps, wall_ns = self.steady_end[0] - self.steady[0], self.steady_end[1] - self.steady[1]
        return {
            "from_step": self.steady[0],
            "steps": steps,
            "wall_s": wall_ns / 1e9,
            "sim_per_wall": steps * self.h / (wall_ns / 1e9) if wall_ns > 0 else None,
            "step_us": percentiles(self.step_wall_ns / 1e3, ("p50", "p99", "max")),
        }

    def main(self) -> int:
        # load the compiled step and actuation stage (numba's cache: ~0.3 s on the first call; a
        # cold cache compiles for seconds) before saying ready, so that step 0 is not a stall that
        # the peers would report as silence or a missed frame
        self.node.report["compiled_at_ready"] = warm_actuation(self.plant, self.actuation, self.h)
        self.node.ready(self.endpoint.address)
        try:
            self.wait_for_start()
            if self.args.mode == "lockstep":
                self.run_lockstep()
            else:
                self.run_realtime()
        finally:
            self.finish()
            self.endpoint.close()
        return EXIT_LOOP_FAILED if self.gates.state_failure or self.overrun_stop else EXIT_OK


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_options(p, PLANT)  # defined in hil.realtime.options, where `hil run` finds them too


def main(argv: list[str] | None = None) -> int:
    return run_node("plant", "hil plant", __doc__.splitlines()[0], add_arguments, PlantServer, argv)


if __name__ == "__main__":
    sys.exit(main())
