"""The summary of a ``hil run``: it merges the three reports (``DIR/{plant,controller,bridge}.json``)
with the tracking metrics computed from the logged arrays (``DIR/*.npz``) by the same
:func:`hil.sim.metrics.compute_metrics` as the in-process simulator, and says when a host stall,
not the controller, explains the time outside the bound.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hil.bench.options import PROCESSES, BenchOptions
from hil.config.scenario import Scenario, build_fault_schedule, build_reference, cases
from hil.io.protocol import INDEX, MessageType
from hil.realtime.timing import STALL_MS, torque_age_ms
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
    scenario: Scenario, out: Path, controller: str, observer: bool, plant_model: str
) -> SimulationResult | None:
    """Rebuild a :class:`SimulationResult` from the run's logged arrays (ground truth from the plant)."""
    try:
        plant = np.load(out / "plant.npz")
        ctrl = np.load(out / "controller.npz")
    except FileNotFoundError:
        return None
    n = len(plant["step"])
    if n == 0:
        return None
    h = scenario.scenario.step_s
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
    )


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


def summarise(
    scenario: Scenario, options: BenchOptions, reports: dict[str, dict[str, Any]], out: Path
) -> dict[str, Any]:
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
    result = tracking_result(scenario, out, controller, observer, model)
    tracking = None
    if result is not None:
        short = scenario.with_duration(len(result.time) * scenario.scenario.step_s)
        tracking = compute_metrics(short, result)
        if plant.get("mode") == "realtime":
            tracking.update(
                stall_attribution(
                    outside_bound(short, result),
                    out,
                    scenario.scenario.step_s,
                    plant.get("time_scale") or 1.0,
                )
            )
    events = [dict(e, process=name) for name in PROCESSES for e in reports[name].get("events", [])]
    steps = plant.get("steps", 0)
    summary = {
        "scenario": scenario.scenario.name,
        "mode": plant.get("mode", options.mode),
        "rate_hz": plant.get("rate_hz"),
        "time_scale": plant.get("time_scale"),
        "plant_model": plant.get("plant_model"),
        "controller": controller,
        "smdo": observer,
        "servo_backend": bridge.get("backend"),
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
        "links": links,
        "tracking": tracking,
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
    return summary


def print_summary(summary: dict[str, Any], log: Callable[[str], object] = print) -> None:
    def pct(d: dict[str, float | None] | None) -> str:
        if not d or all(v is None for v in d.values()):
            return "n/a"
        return " ".join(f"{k} {v:.0f}" for k, v in d.items() if v is not None)

    log(
        f"  mode {summary['mode']}, {summary['rate_hz']:g} Hz"
        + (
            f" at time scale {summary['time_scale']:g}"
            if summary.get("time_scale") not in (None, 1.0)
            else ""
        )
        + f", {summary['steps']} steps, "
        f"{summary['overruns']} overruns, {summary['missed_frames']} missed frames"
    )
    log(f"  lateness (us):       {pct(summary['lateness_us'])}")
    log(f"  execution (us):      {pct(summary['execution_us'])}")
    log(f"  loop latency (us):   {pct(summary['loop_latency_us'])}")
    log(f"  torque age (ms):     {pct(summary.get('torque_age_ms'))}")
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
    stall = summary.get("longest_stall_ms")
    if stall is not None and stall >= STALL_MS:
        log(
            f"  host stall: the loop stalled for up to {stall:.0f} ms (the worst of lateness, loop latency "
            f"and torque age; from {STALL_MS:g} ms the bound can be lost, docs/latency.md): "
            "the tracking figures include it"
        )
    log(f"  failsafe events: {len(summary['failsafe_events'])}; run directory {summary['run_dir']}")
    rec = summary.get("recording")
    if rec:
        total = sum((rec.get("messages") or {}).values())
        log(f"  MCAP: {rec['mcap']} ({total} messages); Rerun: {rec['rerun']}")
