"""The real-time bench's figures on this machine; prints JSON.

Cases, in one run:
- ``timers``: the plant server alone for ``--timer-seconds`` with each wait strategy (sleep,
  hybrid, spin): lateness against the absolute schedule and step execution time;
- ``realtime``: the full stack (plant, controller, bridge with BLDC servos, recorder with MCAP and
  Rerun saving an .rrd; the demo scenario) at 1 kHz for ``--seconds`` (default 60): lateness,
  overruns, loop latency; and the same without the recorder;
- ``lockstep``: the same scenario in lockstep for ``--lockstep-seconds`` of simulated time, with
  and without the recorder: how much faster than real time it runs.

Before and after them, ``host``: ``hil host-check`` for ``--host-seconds`` (the machine's own
stalls, with nothing of the bench running), so that the figures can be read against the host's.

Targets: lateness p99 <= 100 us and p99.9 <= 500 us; overruns <= 0.1 % of steps;
loop latency p99 <= 1 ms; lockstep >= 20 x real time. Each is reported met or not, with the figure.
That is ``--case full`` (about 4 minutes).

``--case schedules`` (the default, about 2 minutes): the real-time loop (demo scenario, 1 kHz, no
recorder) under each schedule of the controller's and the bridge's waits (:data:`SCHEDULES`), in
``--rounds`` interleaved rounds of ``--seconds``: the loop latency, its breakdown by part
(``hil.bench.summary.loop_breakdown``), the share of steps ``k + 1`` that applied the torque of
``STATE(k)``, and the states discarded as stale; with ``hil host-check`` before and after and the
load average beside each run, since another process on the machine moves every figure. Targets
(host fit): loop latency p50 <= 200 us, p99 <= 1 ms; torque of ``STATE(k)`` applied at ``k + 1`` in
>= 99 % of steps.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from hil.bench.launcher import run_bench
from hil.bench.options import BenchOptions
from hil.bench.summary import BREAKDOWN_PARTS
from host_check.check import host_check


def plant_alone(timer: str, seconds: float, out: Path) -> dict:
    run_dir = out / f"plant-{timer}"
    subprocess.run(
        [sys.executable, "-m", "plant_server.server", "--duration", str(seconds), "--autostart",
         "--bind", "127.0.0.1:0", "--controller", "127.0.0.1:9", "--notify", "--timer", timer,
         "--watchdog-ms", "1e9", "--out", str(run_dir)],
        check=True, capture_output=True, timeout=seconds * 5 + 120,
    )  # fmt: skip
    report = json.loads((run_dir / "plant.json").read_text())
    return {k: report[k] for k in ("lateness_us", "execution_us", "overruns", "steps")}


def _host(seconds: float) -> dict:
    """The host check's headline figures (the per-CPU details are `hil host-check --json`'s)."""
    r = host_check(seconds)
    return {
        "longest_stall_ms": r["longest_stall_ms"],
        "fit_for_1khz": r["fit_for_1khz"],
        "stalls_over_10ms": sum(s["gaps_over_10ms"] for s in r["spin"].values()),
        "lost_fraction": {cpu: s["lost_fraction"] for cpu, s in r["spin"].items()},
        "timer_lateness_us": r["timer"]["lateness_us"],
        "steal_fraction": r["steal_fraction"],
    }


SCHEDULES = {
    # the waits of the controller and the bridge, on the CPU they share (the launcher's cpu_plan)
    "both_expect_400us": {
        "controller": ["--poll", "expect", "--spin-margin-us", "400"],
        "bridge": ["--poll", "expect", "--spin-margin-us", "400"],
    },
    # the launcher's default before: the bridge polls around the command's expected arrival too
    "both_expect": {"controller": ["--poll", "expect"], "bridge": ["--poll", "expect"]},
    # the launcher's default before this one: the controller sleeps until 150 us before the state
    "controller_expects_bridge_blocks": {"controller": ["--poll", "expect"], "bridge": ["--poll", "block"]},
    "controller_spins_bridge_expects": {"controller": ["--poll", "busy"], "bridge": ["--poll", "expect"]},
}
"""The candidate schedules of ``--case schedules``, beside ``default`` (the launcher's: the
controller ``--poll busy``, polling with sched_yield so that it is hot when the state comes from the
other CPU; the bridge ``--poll block``: it sleeps in select and the command wakes it on its own CPU,
where one that polled with sched_yield has pushed its own turn back at each yield and waits for the
controller's logging)."""


CASE_OPTIONS = {"default@idle": {"cpu_latency": "off"}}
"""``hil run`` options of a case beside its processes' own: ``default@idle`` is the default with the
CPUs left to halt when idle (``--cpu-latency off``; every other case holds them awake, as ``hil run``
does by default: :mod:`hil.realtime.cpu_latency`)."""


def _parts_p10(run_dir: str) -> dict[str, float]:
    """The p10 of each part of the loop latency over the complete steps (us): the floor each part
    has when nothing delays it, which a loaded host moves much less than the p50."""
    logs = {name: np.load(f"{run_dir}/{name}.npz") for name in ("plant", "controller", "bridge")}
    n = len(logs["plant"]["step"])

    def by_step(log: str, column: str) -> np.ndarray:
        if log == "plant":
            return np.asarray(logs["plant"][column], dtype=float)[:n]
        values, steps = np.full(n, np.nan), logs[log]["step"].astype(int)
        inside = steps < n
        values[steps[inside]] = logs[log][column][inside]
        return values

    parts = {name: by_step(log, column) for name, log, column in BREAKDOWN_PARTS}
    complete = np.isfinite(sum(parts.values())) & np.isfinite(logs["plant"]["loop_latency_ns"][:n])
    if not complete.any():
        return {}
    return {name: float(np.percentile(values[complete], 10)) / 1e3 for name, values in parts.items()}


def _loop_figures(summary: dict) -> dict:
    breakdown = summary.get("loop_breakdown") or {}
    state = summary["links"]["state"]
    return {
        "loop_latency_us": summary["loop_latency_us"],
        "applied_from_previous_state": summary.get("applied_from_previous_state"),
        "stale_states": (state.get("discarded_by_reason") or {}).get("stale"),
        "complete_steps": breakdown.get("complete_steps"),
        "parts_us": breakdown.get("parts_us"),
        "parts_p10_us": _parts_p10(summary["run_dir"]),
        "residual_us": breakdown.get("residual_us"),
        "lateness_us": summary["lateness_us"],
        "longest_stall_ms": summary.get("longest_stall_ms"),
    }


def schedules(args: argparse.Namespace) -> dict:
    """Each schedule of :data:`SCHEDULES` (and the launcher's own default), interleaved."""
    cases = {"default": {}, "default@idle": {}, **SCHEDULES}
    runs: dict[str, list] = {name: [] for name in cases}
    host_before = _host(args.host_seconds)
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for name, extra in cases.items():
                load = os.getloadavg()[0]
                options = BenchOptions(
                    scenario="demo_realtime", duration=args.seconds, out=f"{tmp}/{name}-{r}", record=False,
                    extra=extra, **CASE_OPTIONS.get(name, {}),
                )  # fmt: skip
                summary = run_bench(options, log=lambda *_: None)
                runs[name].append({"load_avg_1min": load, **_loop_figures(summary)})
    host_after = _host(args.host_seconds)
    fit = bool(host_before["fit_for_1khz"] and host_after["fit_for_1khz"])

    def best(name: str, key: str) -> float | None:  # the median over rounds of a loop-latency figure
        values = [
            run["loop_latency_us"][key] for run in runs[name] if run["loop_latency_us"][key] is not None
        ]
        return float(statistics.median(values)) if values else None

    ranking = sorted(cases, key=lambda n: best(n, "p50") or float("inf"))
    chosen = ranking[0]
    applied = statistics.median(run["applied_from_previous_state"] or 0.0 for run in runs[chosen])
    targets = {
        "host_fit_for_1khz": fit,
        "loop_latency_p50_le_200us": {
            "value": best(chosen, "p50"),
            "met": (best(chosen, "p50") or 1e9) <= 200,
        },
        "loop_latency_p99_le_1ms": {
            "value": best(chosen, "p99"),
            "met": (best(chosen, "p99") or 1e9) <= 1000,
        },
        "applied_from_previous_state_ge_99pct": {"value": applied, "met": applied >= 0.99},
    }
    return {
        "benchmark": "realtime_schedules",
        "seconds": args.seconds,
        "rounds": args.rounds,
        "host_before": host_before,
        "host_after": host_after,
        "schedules": {name: {"extra": cases[name], "runs": runs[name]} for name in cases},
        "ranking_by_loop_latency_p50": {
            name: {"p50": best(name, "p50"), "p99": best(name, "p99")} for name in ranking
        },
        "targets_of_the_best": {"schedule": chosen, **targets},
    }


def full(args: argparse.Namespace) -> dict:
    host_before = _host(args.host_seconds)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        timers = {t: plant_alone(t, args.timer_seconds, out) for t in ("sleep", "hybrid", "spin")}
        quiet = {"log": lambda *_: None}
        rt = run_bench(
            BenchOptions(duration=args.seconds, out=str(out / "rt"), rerun=f"save={out}/rt.rrd"), **quiet
        )
        rt_bare = run_bench(BenchOptions(duration=args.seconds, out=str(out / "rt0"), record=False), **quiet)
        lockstep = {"duration": args.lockstep_seconds, "mode": "lockstep"}
        ls = run_bench(BenchOptions(**lockstep, out=str(out / "ls"), rerun="off"), **quiet)
        ls_bare = run_bench(BenchOptions(**lockstep, out=str(out / "ls0"), record=False), **quiet)
    lockstep_speed = args.lockstep_seconds / ls["wall_time_s"]
    # wall time includes start-up; the plant's own per-step time gives the steady speed
    steady_speed = 1e3 / ls["execution_us"]["p50"]
    steady_speed_bare = 1e3 / ls_bare["execution_us"]["p50"]
    lat, loop = rt["lateness_us"], rt["loop_latency_us"]
    keys = ("steps", "overruns", "overrun_fraction", "lateness_us", "execution_us", "loop_latency_us",
            "torque_age_ms", "longest_stall_ms", "controller_compute_us", "applied_from_previous_state",
            "loop_breakdown")  # fmt: skip
    targets = {
        "lateness_p99_le_100us": {"value": lat["p99"], "met": lat["p99"] <= 100.0},
        "lateness_p999_le_500us": {"value": lat["p999"], "met": lat["p999"] <= 500.0},
        "overruns_le_0.1pct": {"value": rt["overrun_fraction"], "met": rt["overrun_fraction"] <= 0.001},
        "loop_latency_p99_le_1ms": {"value": loop["p99"], "met": loop["p99"] <= 1000.0},
        "lockstep_ge_20x": {"value": steady_speed, "met": steady_speed >= 20.0},
        "without_recorder": {
            "lateness_p99_le_100us": rt_bare["lateness_us"]["p99"],
            "lateness_p999_le_500us": rt_bare["lateness_us"]["p999"],
            "overrun_fraction": rt_bare["overrun_fraction"],
            "loop_latency_p99_us": rt_bare["loop_latency_us"]["p99"],
            "lockstep_speed": steady_speed_bare,
        },
    }
    return {
        "benchmark": "realtime_bench",
        "host_before": host_before,
        "host_after": _host(args.host_seconds),
        "timers_plant_alone": timers,
        "realtime": {k: rt[k] for k in (*keys, "links", "recording")},
        "realtime_without_recorder": {k: rt_bare[k] for k in keys},
        "realtime_tracking": {
            k: rt["tracking"][k] for k in ("peak_error_after_onset_rad", "time_outside_bound_s")
        },
        "lockstep": {
            "simulated_s": args.lockstep_seconds,
            "wall_s_including_startup": ls["wall_time_s"],
            "speed_including_startup": lockstep_speed,
            "step_us": ls["execution_us"],
            "speed_steady": steady_speed,
            "controller_compute_us": ls["controller_compute_us"],
            "speed_steady_without_recorder": steady_speed_bare,
            "recording_lost": ls["recording"]["lost"],
        },
        "targets": targets,
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--case", choices=("schedules", "full"), default="schedules")
    parser.add_argument("--seconds", type=float, default=None, help="per run (schedules 5, full 60)")
    parser.add_argument("--rounds", type=int, default=2, help="schedules: interleaved rounds")
    parser.add_argument("--lockstep-seconds", type=float, default=10.0)
    parser.add_argument("--timer-seconds", type=float, default=10.0)
    parser.add_argument("--host-seconds", type=float, default=None, help="host check (schedules 3, full 5)")
    args = parser.parse_args()
    schedule = args.case == "schedules"
    args.seconds = args.seconds or (5.0 if schedule else 60.0)
    args.host_seconds = args.host_seconds or (3.0 if schedule else 5.0)
    print(json.dumps(schedules(args) if schedule else full(args), indent=2))


if __name__ == "__main__":
    main()
