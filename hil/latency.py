"""`hil latency-study`: what command-link delay and jitter do to the controllers.

The study runs in-process: faster than real time, and exactly repeatable for a seed. The link is
the same :class:`hil.netem.Impairment` the UDP proxy uses. Each torque command sent at step
``k`` gets a netem delay draw (or is lost). At step ``j`` the actuator applies the newest command
that has arrived by ``t_j`` (the freshest, as the bench's receivers do), and holds the last one
otherwise. Delays are quantised up to whole steps of ``h``, as a real-time plant sees them: a
command arriving between ``t_{j-1}`` and ``t_j`` is used from step ``j``.

Default sweep: FPBSMC, BSMC and PBC, all with the SMDO, under IV-B2 fault (c). Delays are 0, 2, 5,
10, 20 and 50 ms, each without jitter and with a uniform jitter of a quarter of the delay (netem's
default distribution). It writes ``DIR/latency.csv``, ``DIR/latency.json``, ``DIR/report.md`` and
``DIR/latency.png``, and states per controller the smallest delay at which it leaves its bound.

All cases run as one batch of :mod:`hil.batch` (equal, member for member, to :func:`run_case`,
the scalar run with :class:`DelayedLink`), in about a second.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from hil.metrics import compute_metrics
from hil.netem import Impairment, NetemError, parse
from hil.protocol import CRC, SIZES, MessageType
from hil.scenario import build_run, load_scenario
from hil.simulator import simulate_blocks

DELAYS_MS = (0.0, 2.0, 5.0, 10.0, 20.0, 50.0)
CONTROLLERS = ("fpbsmc", "bsmc", "pbc")


# a COMMAND datagram with its CRC: the size that ``rate`` serialises and ``corrupt`` flips a bit of
COMMAND_DATAGRAM = bytes(SIZES[MessageType.COMMAND] + CRC.size)


class DelayedLink:
    """An actuator behind an impaired command link (same interface as the actuator it wraps).

    Any netem spec applies (:class:`hil.netem.Impairment`, the proxy's own): a lost command never
    arrives; a corrupted copy is dropped, as the receiver's CRC check drops it; a duplicate changes
    nothing (the newest command by send step is applied once); ``rate`` serialises a COMMAND
    datagram's bytes; ``limit`` counts the commands in flight.
    """

    def __init__(self, actuator, impairment: Impairment, step_s: float) -> None:
        self.actuator = actuator
        self.schedule = actuator.schedule
        self.impairment = impairment
        self.h = step_s
        self.reset()

    def reset(self) -> None:
        self.actuator.reset()
        self.in_flight: list[tuple[int, int, np.ndarray]] = []  # (arrival step, send step, command)
        self.applied = np.zeros(3)
        self.applied_step = -1
        self.step = 0

    def deliver(self, t: float, commanded: np.ndarray) -> np.ndarray:
        k = self.step
        self.step += 1
        self.impairment.queued = sum(1 for c in self.in_flight if c[0] > k)  # not yet released at t
        for due, packet in self.impairment.schedule(COMMAND_DATAGRAM, t):
            if packet != COMMAND_DATAGRAM:
                continue  # corrupted: the CRC drops it
            arrival = k + max(0, math.ceil((due - t) / self.h - 1e-9))
            self.in_flight.append((arrival, k, np.asarray(commanded, float).copy()))
        arrived = [c for c in self.in_flight if c[0] <= k]
        if arrived:
            newest = max(arrived, key=lambda c: c[1])
            if newest[1] > self.applied_step:
                self.applied_step, self.applied = newest[1], newest[2]
            self.in_flight = [c for c in self.in_flight if c[0] > k]
        return self.actuator.deliver(t, self.applied)


def link_spec_text(delay_ms: float, jitter_ms: float) -> str:
    """The netem text of a command link with ``delay_ms`` and a uniform ``jitter_ms`` ("" for none)."""
    if jitter_ms:
        return f"delay {delay_ms}ms {jitter_ms}ms"
    return f"delay {delay_ms}ms" if delay_ms else ""


def command_link_text(delay_ms: float, jitter_ms: float, netem: str = "") -> str:
    """The netem text of a case's command link: the delay and uniform jitter, then ``netem``.
    A :class:`hil.netem.NetemError` names the spec and the reason when it cannot be run in
    process: a malformed spec, a lockstep ``steps N``, or two delays."""
    words = netem.lower().split()
    if (delay_ms or jitter_ms) and "delay" in words:
        raise NetemError(
            f"netem spec {netem!r} has a delay of its own; delay_ms and jitter_ms must then be 0"
        )
    text = " ".join(t for t in (link_spec_text(delay_ms, jitter_ms), netem.strip()) if t)
    if parse(text).steps is not None:  # and parse names any malformed word
        raise NetemError(
            f"netem spec {netem!r}: 'steps N' is the bench's lockstep delay; "
            "a scenario's actuation_delay_steps is the in-process one"
        )
    return text


def run_case(
    scenario_name: str,
    controller: str,
    delay_ms: float,
    jitter_ms: float,
    duration: float | None,
    seed: int,
    netem: str = "",
) -> dict:
    """The scalar run of one study case (``netem``: further options of the link, e.g. ``loss 5%``)."""
    scenario = load_scenario(scenario_name)
    if duration:
        scenario = scenario.with_duration(duration)
    text = command_link_text(delay_ms, jitter_ms, netem)
    blocks = build_run(scenario, controller, True)
    blocks = replace(
        blocks, actuator=DelayedLink(blocks.actuator, Impairment(parse(text), seed), scenario.scenario.step_s)
    )
    result = simulate_blocks(blocks, scenario.steps, scenario.scenario.step_s, scenario.scenario.name)
    return _row(controller, delay_ms, jitter_ms, text, compute_metrics(scenario, result))


def _row(controller: str, delay_ms: float, jitter_ms: float, text: str, m: dict) -> dict:
    return {
        "controller": controller,
        "smdo": True,
        "delay_ms": delay_ms,
        "jitter_ms": jitter_ms,
        "netem": text or "none",
        "peak_error_rad": m["peak_error_rad"],
        "peak_error_after_onset_rad": m["peak_error_after_onset_rad"],
        "rms_error_after_tf_rad": m["rms_error_after_tf_rad"],
        "time_outside_bound_s": m["time_outside_bound_s"],
        "breach_steps": m["breach_steps"],
        "finite": m["finite"],
    }


def keeps_bound(row: dict) -> bool:
    return bool(row["finite"]) and row["time_outside_bound_s"] == 0.0


def study(
    scenario: str = "iv_b2_fault_c",
    out: Path = Path("logs/latency"),
    delays=DELAYS_MS,
    jitter_fraction: float = 0.25,
    controllers=CONTROLLERS,
    duration: float | None = None,
    seed: int = 1,
    log=print,
    netem: str = "",
) -> dict:
    """The sweep, as one batch; ``netem`` adds further options to every case's link
    (``loss 5%``: the delays with a lossy link)."""
    out.mkdir(parents=True, exist_ok=True)
    cases = [
        (c, d, j)
        for c in controllers
        for d in delays
        for j in ((0.0, jitter_fraction * d) if d and jitter_fraction else (0.0,))
    ]
    base = load_scenario(scenario)
    if duration:
        base = base.with_duration(duration)
    from hil.batch import BatchCase, BatchSimulator  # noqa: PLC0415 - hil.batch imports this module

    batch = [BatchCase(base, c, True, d, j, link_seed=seed, netem=netem) for c, d, j in cases]
    result = BatchSimulator(batch).run()
    rows = [
        _row(c, d, j, b.link_text, m) for (c, d, j), b, m in zip(cases, batch, result.metrics, strict=True)
    ]
    limits = {}
    for c in controllers:
        for jittered in (False, True) if jitter_fraction else (False,):
            subset = sorted(
                (
                    r
                    for r in rows
                    if r["controller"] == c
                    and (r["jitter_ms"] > 0) == jittered
                    or (r["controller"] == c and r["delay_ms"] == 0)
                ),
                key=lambda r: r["delay_ms"],
            )
            failing = [r["delay_ms"] for r in subset if not keeps_bound(r)]
            limits[f"{c}{' + jitter' if jittered else ''}"] = min(failing) if failing else None
    with open(out / "latency.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    summary = {
        "scenario": scenario,
        "jitter_fraction": jitter_fraction,
        "netem": netem,
        "rows": rows,
        "first_delay_outside_bound_ms": limits,
    }
    (out / "latency.json").write_text(json.dumps(summary, indent=2))
    _figure(rows, controllers, out / "latency.png")
    (out / "report.md").write_text(_report(summary))
    for name, limit in limits.items():
        log(
            f"  {name:16s} "
            + (
                "keeps its bound at every delay tried"
                if limit is None
                else f"leaves its bound from {limit:g} ms"
            )
        )
    return summary


def _report(summary: dict) -> str:
    lines = [
        f"# Latency study: {summary['scenario']}, command link, every controller with the SMDO",
        "",
        "In-process, h = 1 ms; delays quantised up to whole steps; jitter uniform, "
        f"±{summary['jitter_fraction']:.0%} of the delay (netem's default distribution)."
        + (f" Every link also has `{summary['netem']}`." if summary.get("netem") else ""),
        "",
        "| controller | delay (ms) | jitter (ms) | peak |e| after onset (rad) | RMS after Tf (rad) "
        "| outside bound (s) | breaches |",
        "|---|---|---|---|---|---|---|",
    ]

    def g(value) -> str:  # a metric the run was too short for is None
        return "-" if value is None else f"{value:.3g}"

    for r in summary["rows"]:
        lines.append(
            f"| {r['controller']} | {r['delay_ms']:g} | {r['jitter_ms']:g} "
            f"| {g(r['peak_error_after_onset_rad'])} | {g(r['rms_error_after_tf_rad'])} "
            f"| {g(r['time_outside_bound_s'])} | {r['breach_steps']} |"
        )
    lines += ["", "## Where each controller stops keeping its bound", ""]
    for name, limit in summary["first_delay_outside_bound_ms"].items():
        lines.append(
            f"- **{name}**: "
            + (
                "inside the bound at every delay tried"
                if limit is None
                else f"leaves the bound from **{limit:g} ms**"
            )
        )
    lines += ["", "![latency](latency.png)", ""]
    return "\n".join(lines)


def _figure(rows: list[dict], controllers, path: Path) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for c in controllers:
        for jittered, style in ((False, "-o"), (True, "--s")):
            if jittered and not any(r["jitter_ms"] > 0 for r in rows):
                continue  # a study without jitter
            subset = sorted(
                (
                    r
                    for r in rows
                    if r["controller"] == c and ((r["jitter_ms"] > 0) == jittered or r["delay_ms"] == 0)
                ),
                key=lambda r: r["delay_ms"],
            )
            x = [max(r["delay_ms"], 0.5) for r in subset]
            label = c + (" + jitter" if jittered else "")
            peak = [min(max(r["peak_error_after_onset_rad"], 1e-6), 10.0) for r in subset]
            axes[0].plot(x, peak, style, label=label)
            axes[1].plot(x, [r["time_outside_bound_s"] for r in subset], style, label=label)
    axes[0].axhline(10.0, color="k", lw=0.8, ls=":")
    axes[0].text(0.55, 12.0, "diverged (clipped at 10 rad)", fontsize=8)
    axes[0].set(
        yscale="log",
        xscale="log",
        xlabel="command delay (ms; 0 plotted at 0.5)",
        ylabel="peak |e| after fault onset (rad)",
    )
    axes[1].set(xscale="log", xlabel="command delay (ms; 0 plotted at 0.5)", ylabel="time outside F(t) (s)")
    for ax in axes:
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.suptitle("Delay and jitter on the command link, IV-B2 fault (c), with SMDO")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
