"""The summary of a ``hil run``: it merges the three reports (``DIR/{plant,controller,bridge}.json``)
with the tracking metrics computed from the logged arrays (``DIR/*.npz``) by the same
:func:`hil.sim.metrics.compute_metrics` as the in-process simulator, says when a host stall,
not the controller, explains the time outside the bound, and gives the run's verdict
(:func:`judge`: ``healthy``, ``degraded`` or ``failed``, :mod:`hil.realtime.health`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from hil.bench.options import PROCESSES, BenchOptions
from hil.config.scenario import Scenario, build_fault_schedule, build_reference, cases
from hil.io.protocol import INDEX, MessageType
from hil.realtime import health
from hil.realtime.cpu_latency import describe as describe_cpu_latency
from hil.realtime.timing import STALL_MS, percentiles, torque_age_ms
from hil.sim.metrics import compute_metrics, outside_bound
from hil.sim.simulator import SimulationResult, model_mismatch_disturbance

STATE_ROW = INDEX[MessageType.STATE]  # the row of each STATE field in the plant's logged truth


def _by_step(steps: np.ndarray, values: np.ndarray, n: int, fill: float = np.nan) -> np.ndarray:
    """Spread per-message rows onto plant steps 0..n-1 (holding the last value over gaps)."""
    shape = (n,) + values.shape[1:]
    out = np.full(shape, fill, dtype=float)
    if len(steps):
        valid = steps < n
        out[steps[valid]] = values[valid]
        # hold the previous value over steps with no message
        for k in range(1, n):
            if np.isnan(out[k]).any():
                out[k] = out[k - 1]
    return np.nan_to_num(out, nan=0.0)


def tracking_result(
    scenario: Scenario, out: Path, controller: str, observer: bool, plant_model: str, h: float | None = None
) -> SimulationResult | None:
    """Rebuild a :class:`SimulationResult` from the run's logged arrays (ground truth from the plant);
    ``h``: the run's step (``--rate``; default the scenario's). The reference is the scenario's, as
    the controller built it, sampled at the run's steps."""
    try:
        plant = np.load(out / "plant.npz")
        ctrl = np.load(out / "controller.npz")
    except FileNotFoundError:
        return None
    n = len(plant["step"])
    if n == 0:
        return None
    h = scenario.scenario.step_s if h is None else h
    time_s = np.arange(n) * h
    truth = plant["truth"]  # (steps, STATE rows, 3): each step's STATE payload
    attitude, rate = truth[:, STATE_ROW["attitude"]], truth[:, STATE_ROW["attitude_rate"]]
    reference = build_reference(scenario)
    reference.reset()
    ref = np.array([reference.sample(t).attitude for t in time_s])
    reference.reset()
    ref_rate = np.array([reference.sample(t).rate for t in time_s])
    steps = ctrl["step"].astype(int) if len(ctrl["step"]) else np.zeros(0, int)
    commanded = _by_step(steps, ctrl["torque"], n) if len(steps) else np.zeros((n, 3))
    estimate = _by_step(steps, ctrl["estimate"], n) if len(steps) else np.zeros((n, 3))
    bound = _by_step(steps, ctrl["bound"], n, fill=-1.0) if len(steps) else np.full((n, 3), -1.0)
    breached = (
        _by_step(steps, ctrl["breached"].astype(float), n, fill=0.0) > 0.5
        if len(steps)
        else np.zeros((n, 3), bool)
    )
    schedule = build_fault_schedule(scenario)
    eta_bias = [schedule.at(t) for t in time_s]
    applied = plant["applied"]
    disturbance = plant["disturbance"]
    if plant_model == "second_order":
        lumped = applied - commanded + disturbance
    else:
        inertia = scenario.plant_inertia() * scenario.plant.controller_inertia_scale
        lumped = model_mismatch_disturbance(rate, commanded, inertia, h)
    law_bound = np.where(bound[:, 0] >= 0, bound[:, 0], np.nan)
    return SimulationResult(
        scenario=scenario.scenario.name,
        controller=controller,
        observer=observer,
        time=time_s,
        attitude=attitude,
        rate=rate,
        reference=ref,
        reference_rate=ref_rate,
        commanded_torque=commanded,
        delivered_torque=applied,
        disturbance_torque=disturbance,
        lumped_disturbance=lumped,
        disturbance_estimate=estimate,
        law_bound=law_bound,
        breached=breached,
        efficiency=np.array([e for e, _ in eta_bias]),
        bias=np.array([b for _, b in eta_bias]),
        applied_torque=applied,  # what the plant applied (after the servos, the faults and its brakes)
    )


BREAKDOWN_PARTS = (
    ("state_transit", "controller", "transit_ns"),
    ("controller_wake", "controller", "wake_ns"),
    ("controller_compute", "controller", "turnaround_ns"),
    ("command_transit", "bridge", "transit_ns"),
    ("bridge_wake", "bridge", "wake_ns"),
    ("bridge_compute", "bridge", "turnaround_ns"),
    ("delivered_transit", "plant", "delivered_transit_ns"),
    ("plant_wake", "plant", "plant_wake_ns"),
)
"""The parts of the loop latency, in the order of the loop, and the log each is taken from.

Every process stamps, on CLOCK_REALTIME (the clock of the header's ``send_time_ns``), the kernel's
arrival of the datagram it used (``SO_TIMESTAMPNS``), its read, and the header stamp of what it
sent (:class:`hil.realtime.transport.Endpoint`). A transit is the sender's stamp to the kernel's
arrival (the sender's encode and ``sendto``, the kernel's path); a wake-up the arrival to the read
(the receiver was asleep, busy, or waiting for its CPU); a compute the read to the send (decode,
checks, the law or the servos, encode). The parts of one step telescope to the state's send to the
plant's read of the delivered torque (``wall_loop_ns``, the plant's own figure)."""


def _rows_by_step(data: Any, names: list[str], n: int) -> dict[str, np.ndarray]:
    """Per-message rows of a log spread onto steps 0..n-1 (NaN where the log has no row)."""
    steps = np.asarray(data["step"]).astype(np.int64) if "step" in data else np.zeros(0, np.int64)
    inside = (steps >= 0) & (steps < n)
    out = {}
    for name in names:
        values = np.full(n, np.nan)
        if name in data:
            values[steps[inside]] = np.asarray(data[name], dtype=float)[inside]
        out[name] = values
    return out


def loop_breakdown(out: Path) -> dict[str, Any] | None:
    """The loop latency, part by part (:data:`BREAKDOWN_PARTS`), over the complete steps: those
    whose state the controller used, whose command the bridge used, and whose delivered torque
    reached the plant. p50 and p99 of each part (us), and the check that they add up: ``residual``
    is the plant's loop latency (its monotonic clock, from before the state's encode to after the
    delivered torque's decode) minus the sum of the parts, never negative, and
    ``sum_differs_from_wall_loop`` counts the steps whose parts do not add up exactly to the
    plant's own stamps (a lockstep state resent: the controller used a later copy). ``None``
    without the three logs or their stamps."""
    try:
        with np.load(out / "plant.npz") as plant_file:
            plant = {k: plant_file[k] for k in plant_file.files}
        with np.load(out / "controller.npz") as ctrl_file:
            controller = {
                k: ctrl_file[k] for k in ("step", "transit_ns", "wake_ns", "turnaround_ns") if k in ctrl_file
            }
        with np.load(out / "bridge.npz") as bridge_file:
            bridge = {
                k: bridge_file[k]
                for k in ("step", "transit_ns", "wake_ns", "turnaround_ns")
                if k in bridge_file
            }
    except (OSError, ValueError):
        return None
    if "wall_loop_ns" not in plant or "transit_ns" not in controller or "transit_ns" not in bridge:
        return None
    n = len(plant["step"])
    logs = {
        "controller": _rows_by_step(controller, ["transit_ns", "wake_ns", "turnaround_ns"], n),
        "bridge": _rows_by_step(bridge, ["transit_ns", "wake_ns", "turnaround_ns"], n),
        "plant": {
            k: np.asarray(plant[k], dtype=float)[:n] for k in ("delivered_transit_ns", "plant_wake_ns")
        },
    }
    parts = {name: logs[log][column] for name, log, column in BREAKDOWN_PARTS}
    loop = np.asarray(plant["loop_latency_ns"], dtype=float)[:n]
    wall = np.asarray(plant["wall_loop_ns"], dtype=float)[:n]
    total = np.sum(list(parts.values()), axis=0) if n else np.zeros(0)
    complete = np.isfinite(total) & np.isfinite(loop) & np.isfinite(wall)
    us = 1e-3

    def pct(values: np.ndarray) -> dict[str, float | None]:
        return percentiles(values[complete] * us, ("p50", "p99"))

    residual = (loop - total)[complete] * us

    return {
        "complete_steps": int(np.count_nonzero(complete)),
        "steps": n,
        "parts_us": {name: pct(values) for name, values in parts.items()},
        "sum_us": pct(total),
        "loop_latency_us": pct(loop),
        "residual_us": {
            "min": float(residual.min()) if residual.size else None,
            **percentiles(residual, ("p50", "p99", "max")),
        },
        "sum_differs_from_wall_loop": int(np.count_nonzero(total[complete] != wall[complete])),
    }


def applied_from_previous_state(out: Path) -> float | None:
    """Real time: the fraction of steps ``k + 1`` (of the steps after the first) whose applied
    torque was computed from ``STATE(k)``, the state sent one period before (``applied_step``
    in ``plant.npz``). The rest applied an older torque (the loop took longer than a period,
    or the state was discarded as stale) or the failsafe."""
    try:
        with np.load(out / "plant.npz") as data:
            applied_step = np.asarray(data["applied_step"], dtype=np.int64)
    except (OSError, ValueError, KeyError):
        return None
    if len(applied_step) < 2:
        return None
    return float(np.mean(applied_step[1:] == np.arange(len(applied_step) - 1)))


def _link(sent: int, receiver: dict[str, Any] | None) -> dict[str, Any]:
    """One link's accounting, in the words of ``hil.io.protocol.LINK_COUNTERS``: ``sent == received
    + lost`` (without duplicates, and when the sender's own datagrams were not rejected).

    ``lost`` is every datagram that never arrived: the gaps in the receiver's sequence numbers,
    plus ``lost_at_end``, the ones sent after the last one received. The receiver cannot tell
    whether those were lost or still in flight when it stopped (a host stall at the end of a run).
    ``rejected`` arrived and failed a check, ``discarded`` arrived valid and was not used.
    """
    receiver = receiver or {}
    last_seq = receiver.get("last_seq")
    at_end = max(0, int(sent) - (last_seq + 1 if last_seq is not None else 0))
    return {
        "sent": int(sent),
        "received": int(receiver.get("received", 0)),
        "rejected": int(receiver.get("rejected", 0)),
        "lost": int(receiver.get("lost", 0)) + at_end,  # never arrived
        "lost_at_end": at_end,  # of those: sent after the last one received (lost or in flight)
        "discarded": int(receiver.get("discarded", 0)),  # arrived, valid, not used (stale, duplicate, ...)
        "resynchronised": int(receiver.get("resynchronised", 0)),
        "transit_us": receiver.get("transit_us"),
        "rejected_by_reason": receiver.get("rejected_by_reason", {}),
        "discarded_by_reason": receiver.get("discarded_by_reason", {}),
    }


def longest_stall_ms(summary: dict[str, Any]) -> float | None:
    """The longest stall of the loop (ms of simulated time), from the plant's three clocks.

    Lateness shows a stall of the plant; loop latency one in the answer to a state; the torque's
    age a stall of the controller or the bridge, which then answers only the newest state, so its
    loop latency looks short. ``None`` when none of them was measured.
    """
    figures = [
        (summary.get("lateness_us") or {}).get("max"),
        (summary.get("loop_latency_us") or {}).get("max"),
        (summary.get("torque_age_ms") or {}).get("max"),
    ]
    # lateness and loop latency are wall time; at a time scale s, a wall stall of T is s T of
    # simulated time, which is what the controller sees (the torque's age is in simulated time)
    wall = summary.get("time_scale") or 1.0
    scale = (1e-3 * wall, 1e-3 * wall, 1.0)
    values = [v * k for v, k in zip(figures, scale, strict=True) if v is not None]
    return max(values) if values else None


STALL_RECOVERY_S = 0.5
"""How long after a stall time outside the bound is put down to it. On a breach the funnel opens
and closes again at its own rate; in the demo the error was back inside within 0.3 s of a 38 ms
stall (docs/bench.md). A stated window, not a fit: the summary reports both figures."""


def stall_steps(out: Path, step_s: float, time_scale: float = 1.0) -> np.ndarray | None:
    """Per step: did the loop stall for ``STALL_MS`` or more (simulated time) at this step?

    The plant's three clocks per step, as :func:`longest_stall_ms` takes their maxima: the
    lateness of the step, the loop latency of its state, and the age of its torque."""
    try:
        plant = np.load(out / "plant.npz")
    except FileNotFoundError:
        return None
    wall_ms = 1e-6 * time_scale  # ns of wall time -> ms of simulated time
    clocks = np.vstack(
        [
            plant["lateness_ns"] * wall_ms,
            plant["loop_latency_ns"] * wall_ms,
            torque_age_ms(plant["applied_step"], step_s),
        ]
    )
    return np.nan_to_num(clocks, nan=0.0).max(axis=0) >= STALL_MS


def stall_attribution(
    outside: np.ndarray, out: Path, step_s: float, time_scale: float = 1.0
) -> dict[str, float | None]:
    """How much of the time outside the bound followed a stall (within ``STALL_RECOVERY_S``).

    ``stalls``: episodes of consecutive stalled steps. ``time_outside_bound_after_stall_s``: the
    time outside the bound at steps within the window after a stalled step. The rest is the
    controller's own (or the plant's), with the loop running on time."""
    stalled = stall_steps(out, step_s, time_scale)
    if stalled is None or len(stalled) != len(outside):
        return {"stalls": None, "time_outside_bound_after_stall_s": None, "time_after_stall_s": None}
    window = int(round(STALL_RECOVERY_S / step_s))
    steps = np.arange(len(stalled))
    last = np.maximum.accumulate(np.where(stalled, steps, -1))  # the last stalled step so far
    after = (last >= 0) & (steps - last <= window)
    episodes = int(np.count_nonzero(stalled[1:] & ~stalled[:-1]) + (1 if len(stalled) and stalled[0] else 0))
    return {
        "stalls": episodes,
        "time_outside_bound_after_stall_s": float(np.count_nonzero(outside & after) * step_s),
        # how much of the run those windows cover: with many stalls, most of it, and the split
        # above then says little
        "time_after_stall_s": float(np.count_nonzero(after) * step_s),
    }


def failsafe_steps(
    plant: dict[str, np.ndarray], events: list[dict[str, Any]], step_s: float
) -> tuple[np.ndarray, str]:
    """Per step: did the plant apply its failsafe torque instead of a delivered one? And where
    that came from.

    The plant's own per-step flag (``failsafe`` in ``plant.npz``) when it logs one. Otherwise it
    is rebuilt from the plant's events: each lockstep ``missed_frame``, and, in real time, each
    stretch from a ``watchdog`` event to the next ``watchdog_recovered`` (or the end of the run)."""
    n = len(plant["step"])
    if "failsafe" in plant:
        return np.asarray(plant["failsafe"], dtype=bool)[:n], "plant.npz"
    flag = np.zeros(n, dtype=bool)
    for event in events:
        if event.get("kind") == "missed_frame" and event.get("step") is not None:
            if 0 <= int(event["step"]) < n:
                flag[int(event["step"])] = True
    start = None
    for event in sorted(events, key=lambda e: e.get("wall_time_ns", 0)):
        if event.get("kind") == "watchdog" and start is None:
            start = int(event.get("step", round(event.get("sim_time_s", 0.0) / step_s)))
        elif event.get("kind") == "watchdog_recovered" and start is not None:
            end = int(round(event.get("sim_time_s", 0.0) / step_s))
            flag[max(start, 0) : max(end, start)] = True
            start = None
    if start is not None:
        flag[max(start, 0) :] = True
    return flag, "derived from the plant's events"


def _longest_run(flag: np.ndarray) -> int:
    """The longest stretch of consecutive True values."""
    if not flag.any():
        return 0
    edges = np.diff(np.concatenate([[0], flag.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return int((ends - starts).max())


def _first_nonfinite(values: np.ndarray) -> int | None:
    """The first step (row) with a non-finite value, or None."""
    bad = ~np.isfinite(np.asarray(values, dtype=float).reshape(len(values), -1)).all(axis=1)
    return int(np.argmax(bad)) if bad.any() else None


def loop_integrity(out: Path, plant_report: dict[str, Any], events: list[dict[str, Any]], step_s: float):
    """What the plant's logged arrays say about the loop, whatever events were recorded:
    the time in failsafe (total and longest stretch, against the limit), and the first step
    whose ground truth or applied torque is non-finite. ``(figures, per-step failsafe flag)``;
    ``(None, None)`` without arrays."""
    try:
        with np.load(out / "plant.npz") as data:
            plant = {k: data[k] for k in data.files}
    except (OSError, ValueError):
        return None, None
    flag, source = failsafe_steps(plant, [e for e in events if e.get("process") == "plant"], step_s)
    limit_ms = plant_report.get("failsafe_limit_ms") or health.FAILSAFE_LIMIT_MS
    figures = {
        "failsafe_s": float(np.count_nonzero(flag) * step_s),
        "failsafe_longest_s": float(_longest_run(flag) * step_s),
        "failsafe_limit_s": float(limit_ms) / 1e3,
        "failsafe_source": source,
        "first_nonfinite_step": {
            "truth": _first_nonfinite(plant["truth"]) if len(plant["step"]) else None,
            "applied": _first_nonfinite(plant["applied"]) if len(plant["step"]) else None,
        },
    }
    return figures, flag


def _process_findings(summary: dict[str, Any], died: set[str]) -> list[tuple[str, str]]:
    """Failed for each loop process that exited non-zero, was killed or wrote no report; degraded
    for a recorder that could not write."""
    found: list[tuple[str, str]] = []
    for name, p in (summary.get("processes") or {}).items():
        code = p.get("exit_code")
        if name in died:
            continue  # the launcher's process_died event says it
        if code not in (None, health.EXIT_OK):
            reason = f"{name} ended with {health.describe_exit(code)}"
            found.append((health.FAILED_VERDICT, reason + (f": {p['error']}" if p.get("error") else "")))
        elif p.get("error") and "no report" in str(p.get("error")):
            found.append((health.DEGRADED_VERDICT, f"{name}: {p['error']}"))
    rec = summary.get("recording") or {}
    missing = {link: n for link, n in (rec.get("missing") or {}).items() if n}
    if missing:
        lacks = ", ".join(f"{n} {link}" for link, n in missing.items())
        text = health.DEGRADED["recording_incomplete"]
        found.append((health.DEGRADED_VERDICT, f"recording_incomplete: {text} (lacks {lacks})"))
    if rec.get("write_error"):
        text = health.DEGRADED["log_write_failed"]
        found.append((health.DEGRADED_VERDICT, f"log_write_failed: {text} (recorder: {rec['write_error']})"))
    elif rec and rec.get("exit_code") not in (None, health.EXIT_OK):
        found.append(
            (
                health.DEGRADED_VERDICT,
                f"the recorder ended with {health.describe_exit(rec.get('exit_code'))}: "
                "the log is incomplete",
            )
        )
    return found


RECORDED_TOPICS = {
    "state": "/plant/state",
    "command": "/controller/command",
    "delivered": "/bridge/delivered",
}
"""Each link's topic in the MCAP: the recorder gets a copy of every datagram the link's sender sends."""


def recording_missing(links: dict[str, Any], messages: dict[str, int]) -> dict[str, int]:
    """Per link, the datagrams its sender sent (``links[link]["sent"]``) that are not in the MCAP
    (the recorder's ``messages`` per topic): 0 when every one was recorded. A sender that wrote no
    report (killed) has no ``sent``: its link is not judged."""
    out = {}
    for link, topic in RECORDED_TOPICS.items():
        sent = (links.get(link) or {}).get("sent")
        if sent:
            out[link] = max(0, int(sent) - int(messages.get(topic, 0)))
    return out


def judge(summary: dict[str, Any]) -> tuple[str, list[str]]:
    """The verdict of a run and its reasons (:func:`hil.realtime.health.verdict`), from its summary.

    From the events every process recorded (and the launcher's ``process_died``), and from what
    the summary measured itself: no step at all, a non-finite value in the plant's logged truth
    or applied torque, the failsafe held longer than its limit (failed); any time in failsafe, a
    host stall of ``STALL_MS`` or more, skipped periods, a log that could not be written
    (degraded); a process that exited non-zero or was killed (failed)."""
    events = summary.get("events") or []
    kinds = {e.get("kind") for e in events}
    died = {str(e.get("process")) for e in events if e.get("kind") == "process_died"}
    extra = _process_findings(summary, died)
    F, D = health.FAILED_VERDICT, health.DEGRADED_VERDICT
    if not summary.get("steps"):
        if "plant" in died:  # its report and logs died with it: how far it got is unknown
            extra.append((F, "no steps: the plant died before it wrote its log (how far it ran is unknown)"))
        else:
            extra.append((F, "no steps: the plant ran no step"))
    loop = summary.get("loop") or {}
    for what, step in (loop.get("first_nonfinite_step") or {}).items():
        if step is not None:
            extra.append((F, f"non-finite {what}: the plant's logged {what} is non-finite from step {step}"))
    longest, limit = loop.get("failsafe_longest_s") or 0.0, loop.get("failsafe_limit_s")
    if limit is not None and longest > limit and "failsafe_limit" not in kinds:
        extra.append(
            (F, f"failsafe_limit: {health.FAILED['failsafe_limit']} ({longest:.3g} s > {limit:.3g} s)")
        )
    if loop.get("failsafe_s"):
        extra.append(
            (
                D,
                f"failsafe: the plant applied its failsafe for {loop['failsafe_s']:.3g} s "
                f"(longest {longest:.3g} s)",
            )
        )
    stall = summary.get("longest_stall_ms")
    if stall is not None and stall >= STALL_MS:
        extra.append(
            (
                D,
                f"host_stall: {health.DEGRADED['host_stall']} for up to {stall:.0f} ms "
                f"(from {STALL_MS:g} ms the bound can be lost)",
            )
        )
    for error in summary.get("write_errors") or []:  # the launcher's own: the summary file
        extra.append((D, f"log_write_failed: {health.DEGRADED['log_write_failed']} (launcher: {error})"))
    if summary.get("skipped_periods"):
        extra.append((D, f"skipped periods: the plant skipped {summary['skipped_periods']} periods"))
    return health.verdict(events, extra)


def _count_failsafe_as_outside(
    tracking: dict[str, Any], outside: np.ndarray, failsafe: np.ndarray | None, scenario: Scenario
) -> np.ndarray:
    """Time in failsafe counts as time outside the bound: the loop was not closed, whatever the
    error was. ``tracking``'s times outside the bound (all, after ``T_f``) are recounted."""
    if failsafe is None or len(failsafe) != len(outside):
        return outside
    both = outside | failsafe
    h = scenario.scenario.step_s
    after_tf = np.arange(len(both)) * h >= scenario.gains.fpbsmc.Tf
    tracking["time_outside_bound_s"] = float(np.count_nonzero(both) * h)
    tracking["time_outside_bound_after_tf_s"] = float(np.count_nonzero(both & after_tf) * h)
    tracking["time_in_failsafe_s"] = float(np.count_nonzero(failsafe) * h)
    return both


def summarise(
    scenario: Scenario,
    options: BenchOptions,
    reports: dict[str, dict[str, Any]],
    out: Path,
    launcher_events: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """The summary of a run from its reports and arrays, with its verdict (:func:`judge`).
    ``launcher_events`` are what the launcher saw itself (a process that died)."""
    plant, ctrl, bridge = reports["plant"], reports["controller"], reports["bridge"]
    controller, observer = cases(scenario)[0]
    controller = ctrl.get("controller", options.controller or controller)
    observer = ctrl.get("smdo", observer)
    links = {
        "state": _link(plant.get("links", {}).get("state_sent", 0), ctrl.get("links", {}).get("state")),
        "command": _link(
            ctrl.get("links", {}).get("command_sent", 0), bridge.get("links", {}).get("command")
        ),
        "delivered": _link(
            bridge.get("links", {}).get("delivered_sent", 0), plant.get("links", {}).get("delivered")
        ),
    }
    model = plant.get("plant_model") or options.plant_model or scenario.plant.model
    events = [dict(e, process=name) for name in PROCESSES for e in reports[name].get("events", [])]
    events += launcher_events or []
    # the run's step: --rate's, which the plant reports, else the scenario's
    h = 1.0 / plant["rate_hz"] if plant.get("rate_hz") else scenario.scenario.step_s
    loop, failsafe = loop_integrity(out, plant, events, h)
    result = tracking_result(scenario, out, controller, observer, model, h)
    tracking = None
    if result is not None:
        short = scenario.with_duration(len(result.time) * h)
        short = replace(short, scenario=replace(short.scenario, step_s=h))  # the metrics count steps of h
        tracking = compute_metrics(short, result)
        outside = _count_failsafe_as_outside(tracking, outside_bound(short, result), failsafe, short)
        if plant.get("mode") == "realtime":
            tracking.update(stall_attribution(outside, out, h, plant.get("time_scale") or 1.0))
    steps = plant.get("steps", 0)
    summary = {
        "scenario": scenario.scenario.name,
        "mode": plant.get("mode", options.mode),
        "rate_hz": plant.get("rate_hz"),
        "time_scale": plant.get("time_scale"),
        # lockstep: simulated seconds per wall second in the steady state (the plant's from step 1000)
        "lockstep_steady": plant.get("lockstep_steady"),
        "plant_model": plant.get("plant_model"),
        "controller": controller,
        "smdo": observer,
        "servo_backend": bridge.get("backend"),
        "actuation": plant.get(
            "actuation"
        ),  # the plant's: kind, peak applied torque, brakes' travel and rate
        "steps": steps,
        "overruns": plant.get("overruns"),
        "overrun_fraction": (plant.get("overruns", 0) / steps) if steps else None,
        "skipped_periods": plant.get("skipped_periods"),
        "missed_frames": plant.get("missed_frames"),
        "lateness_us": plant.get("lateness_us"),
        "execution_us": plant.get("execution_us"),
        "loop_latency_us": plant.get("loop_latency_us"),
        "torque_age_ms": plant.get("torque_age_ms"),
        "controller_compute_us": ctrl.get("compute_us"),
        "applied_from_same_step": plant.get("applied_from_same_step"),
        "applied_from_previous_state": applied_from_previous_state(out)
        if plant.get("mode") == "realtime"
        else None,
        "loop_breakdown": loop_breakdown(out),
        "links": links,
        "tracking": tracking,
        "loop": loop,
        "failsafe_events": [e for e in events if e["kind"] in ("watchdog", "missed_frame", "overrun_limit")],
        "events": events,
        "processes": {
            n: {
                "exit_code": reports[n].get("exit_code"),
                "ok": reports[n].get("ok"),
                "error": reports[n].get("error"),
                "rss_mb_at_ready": reports[n].get("rss_mb_at_ready"),
                "rss_mb_at_end_of_run": reports[n].get(
                    "rss_mb_before_save"
                ),  # before the arrays are read back
            }
            for n in PROCESSES
        },
        "final_lateness_us": plant.get("final_lateness_us"),
        "drift_us": plant.get("drift_us"),
        "run_dir": str(out),
    }
    summary["longest_stall_ms"] = longest_stall_ms(summary) if summary["mode"] == "realtime" else None
    set_verdict(summary)
    return summary


def set_verdict(summary: dict[str, Any]) -> None:
    """Put the verdict first in the summary (again after the summary changed, e.g. the recording)."""
    verdict, reasons = judge(summary)
    rest = {k: v for k, v in summary.items() if k not in ("verdict", "verdict_reasons")}
    summary.clear()
    summary.update({"verdict": verdict, "verdict_reasons": reasons, **rest})


def print_summary(summary: dict[str, Any], log: Callable[[str], object] = print) -> None:
    def pct(d: dict[str, float | None] | None) -> str:
        if not d or all(v is None for v in d.values()):
            return "n/a"
        return " ".join(f"{k} {v:.0f}" for k, v in d.items() if v is not None)

    reasons = summary.get("verdict_reasons") or []
    log(f"verdict: {summary.get('verdict', '?')}" + (f" ({'; '.join(reasons)})" if reasons else ""))
    rate = summary.get("rate_hz")
    log(
        f"  mode {summary['mode']}, "
        + (f"{rate:g} Hz" if rate is not None else "rate n/a")
        + (
            f" at time scale {summary['time_scale']:g}"
            if summary.get("time_scale") not in (None, 1.0)
            else ""
        )
        + f", {summary['steps']} steps, "
        f"{summary['overruns']} overruns, {summary.get('skipped_periods') or 0} skipped periods, "
        f"{summary['missed_frames']} missed frames"
    )
    steady = summary.get("lockstep_steady")
    if steady and steady.get("sim_per_wall"):
        log(
            f"  lockstep: {steady['sim_per_wall']:.2f} x real time from step {steady['from_step']} "
            f"(step p50 {steady['step_us']['p50']:.0f} us, p99 {steady['step_us']['p99']:.0f} us)"
        )
    if summary.get("cpu_latency"):
        log(f"  {describe_cpu_latency(summary['cpu_latency'])}")
    log(f"  lateness (us):       {pct(summary['lateness_us'])}")
    log(f"  execution (us):      {pct(summary['execution_us'])}")
    log(f"  loop latency (us):   {pct(summary['loop_latency_us'])}")
    log(f"  torque age (ms):     {pct(summary.get('torque_age_ms'))}")
    previous = summary.get("applied_from_previous_state")
    if previous is not None:
        log(f"  torque from STATE(k) applied at step k+1: {100 * previous:.1f} % of steps")
    _print_breakdown(summary.get("loop_breakdown"), log)
    for name, link in summary["links"].items():
        log(
            f"  link {name:10s} sent {link['sent']} received {link['received']} lost {link['lost']} "
            f"rejected {link['rejected']} discarded {link['discarded']}"
        )
    t = summary.get("tracking")
    if t:

        def g(key: str) -> str:
            v = t.get(key)
            return "n/a" if v is None else f"{v:.3g}"

        after_stall = ""
        if t.get("stalls"):
            after_stall = (
                f" ({g('time_outside_bound_after_stall_s')} s of it within {STALL_RECOVERY_S:g} s after "
                f"one of {t['stalls']} stalls of {STALL_MS:g} ms or more; those windows cover "
                f"{g('time_after_stall_s')} s of the run)"
            )
        log(
            f"  tracking: peak |e| {g('peak_error_rad')} rad, after onset {g('peak_error_after_onset_rad')}, "
            f"RMS after Tf {g('rms_error_after_tf_rad')}, outside bound {g('time_outside_bound_s')} s"
            + after_stall
        )
    actuation = summary.get("actuation") or {}
    if actuation.get("kind") not in (None, "ideal"):  # what the plant could apply of the command
        peak, saturated = actuation.get("peak_applied_torque_Nm", 0.0), actuation.get("saturated_steps", 0)
        log(
            f"  actuation: {actuation['kind']}, peak applied torque {peak:.3g} N m, "
            f"saturated on {saturated} of {summary.get('steps', 0)} steps"
        )
    stall = summary.get("longest_stall_ms")
    if stall is not None and stall >= STALL_MS:
        log(
            f"  host stall: the loop stalled for up to {stall:.0f} ms (the worst of lateness, loop latency "
            f"and torque age; from {STALL_MS:g} ms the bound can be lost, docs/latency.md): "
            "the tracking figures include it"
        )
    loop = summary.get("loop") or {}
    failsafe = (
        f" ({loop['failsafe_s']:.3g} s in failsafe, longest {loop['failsafe_longest_s']:.3g} s, "
        f"limit {loop['failsafe_limit_s']:.3g} s; counted as outside the bound)"
        if loop.get("failsafe_s")
        else ""
    )
    log(f"  failsafe events: {len(summary['failsafe_events'])}{failsafe}; run directory {summary['run_dir']}")
    _print_mavlink(summary.get("mavlink"), log)
    rec = summary.get("recording")
    if rec:
        total = sum((rec.get("messages") or {}).values())
        log(f"  MCAP: {rec['mcap']} ({total} messages); Rerun: {rec['rerun']}")


def _print_breakdown(breakdown: dict[str, Any] | None, log: Callable[[str], object]) -> None:
    """The loop latency part by part (:func:`loop_breakdown`): one line per part, p50 and p99."""
    if not breakdown or not breakdown.get("complete_steps"):
        return
    log(f"  loop latency by part (us, {breakdown['complete_steps']} complete steps):  p50     p99")
    for name, figures in breakdown["parts_us"].items():
        log(f"    {name.replace('_', ' '):22s} {figures['p50']:9.1f} {figures['p99']:9.1f}")
    total, residual = breakdown["sum_us"], breakdown["residual_us"]
    log(
        f"    {'sum of the parts':22s} {total['p50']:9.1f} {total['p99']:9.1f}   "
        f"(loop latency minus the sum: p50 {residual['p50']:.1f}, p99 {residual['p99']:.1f}, "
        f"min {residual['min']:.1f}; {breakdown['sum_differs_from_wall_loop']} steps whose parts "
        "differ from the plant's own stamps)"
    )


def _print_mavlink(mavlink: dict[str, Any] | None, log: Callable[[str], object]) -> None:
    """The MAVLink backend's block of the summary (the bridge's report of the vehicle link)."""
    if not mavlink:
        return
    echo = mavlink.get("echo_delay") or {}
    delay = echo.get("ms") or {}
    echo_text = (
        f"echo delay p50 {delay['p50']:.1f} ms p99 {delay['p99']:.1f} ms ({echo.get('changes_seen')} changes)"
        if delay
        else "echo delay n/a"
    )
    log(
        f"  mavlink: {mavlink.get('device')}, command {mavlink.get('command')}, feedback "
        f"{mavlink.get('feedback')} ({mavlink.get('feedback_meaning')}); control "
        f"{mavlink.get('control_rate_hz', 0):g} Hz, vehicle {mavlink.get('vehicle_rate_hz', 0):g} Hz"
    )
    log(
        f"    commands sent {mavlink.get('commands_sent')}, feedback received "
        f"{mavlink.get('feedback_received')}, link losses {mavlink.get('link_losses')}, "
        f"reconnects {mavlink.get('reconnects')}, {echo_text}; signing {mavlink.get('signing')}"
    )
