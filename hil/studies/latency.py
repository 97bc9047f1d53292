"""`hil latency-study`: what command-link delay and jitter do to the controllers.

The study runs in-process: faster than real time, and exactly repeatable for a seed. The link is
:class:`hil.sim.link.DelayedLink`, with the same :class:`hil.core.netem.Impairment` the UDP proxy
uses.

Default sweep: FPBSMC, BSMC and PBC, all with the SMDO, under IV-B2 fault (c). Delays are 0, 2, 5,
10, 20 and 50 ms, each without jitter and with a uniform jitter of a quarter of the delay (netem's
default distribution). It writes ``DIR/latency.csv``, ``DIR/latency.json``, ``DIR/report.md`` and
``DIR/latency.png``, and states per controller the smallest delay at which it leaves its bound.

All cases run as one batch of :mod:`hil.sim.batch` (equal, member for member, to :func:`run_case`,
the scalar run with :class:`DelayedLink`), in about a second. A user's law (``--controllers
package.module:ClassName``, :mod:`hil.config.controllers`) takes the batch's scalar fallback: the
study says so, with the speed it got.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from hil.config.controllers import resolve_controller
from hil.config.scenario import build_run, load_scenario
from hil.core.netem import Impairment, parse
from hil.sim.link import DelayedLink, command_link_text
from hil.sim.metrics import compute_metrics, keeps_bound
from hil.sim.simulator import simulate_blocks

DELAYS_MS = (0.0, 2.0, 5.0, 10.0, 20.0, 50.0)
CONTROLLERS = ("fpbsmc", "bsmc", "pbc")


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
        "law_failure": "{kind}: {message}".format(**m["law_failure"]) if "law_failure" in m else "",
    }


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
    progress: Callable[[int, int], object] | None = None,
) -> dict:
    """The sweep, as one batch; ``netem`` adds further options to every case's link
    (``loss 5%``: the delays with a lossy link). ``progress(done_steps, steps)`` is called as the
    batch advances (``hil latency-study`` draws its progress bar with it)."""
    base = load_scenario(scenario)  # a bad scenario or duration before anything is written
    if duration:
        base = base.with_duration(duration)
    for c in controllers:  # a user's law imports and its parameters check, before anything runs
        resolve_controller(c, base.controller, "--controllers", "controllers")
    out.mkdir(parents=True, exist_ok=True)
    cases = [
        (c, d, j)
        for c in controllers
        for d in delays
        for j in ((0.0, jitter_fraction * d) if d and jitter_fraction else (0.0,))
    ]
    from hil.sim.batch import BatchCase, BatchSimulator

    batch = [BatchCase(base, c, True, d, j, link_seed=seed, netem=netem) for c, d, j in cases]
    result = BatchSimulator(batch, log=lambda line: log(f"  {line}")).run(progress=progress)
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
        "scalar_fallback": result.fallback,  # users' laws: how many runs, at what speed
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
        + (f" Every link also has `{summary['netem']}`." if summary.get("netem") else "")
        + (f" {summary['scalar_fallback']['line']}." if summary.get("scalar_fallback") else ""),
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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
            peaks = [r["peak_error_after_onset_rad"] for r in subset]  # None: the run ends before the onset
            peak = [math.nan if p is None else min(max(p, 1e-6), 10.0) for p in peaks]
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
