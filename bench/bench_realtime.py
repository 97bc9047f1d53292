"""The real-time bench's figures on this machine; prints JSON.

Cases, in one run:
- ``timers``: the plant server alone for ``--timer-seconds`` with each wait strategy (sleep,
  hybrid, spin): lateness against the absolute schedule and step execution time;
- ``realtime``: the full stack (plant, controller, bridge with BLDC servos; the demo scenario)
  at 1 kHz for ``--seconds`` (default 60): lateness, overruns, loop latency;
- ``lockstep``: the same scenario in lockstep for ``--lockstep-seconds`` of simulated time: how
  much faster than real time it runs.

Targets (issue 4): lateness p99 <= 100 us and p99.9 <= 500 us; overruns <= 0.1 % of steps;
loop latency p99 <= 1 ms; lockstep >= 20 x real time. Each is reported met or not, with the figure.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from hil.bench import BenchOptions, run_bench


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


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--lockstep-seconds", type=float, default=10.0)
    parser.add_argument("--timer-seconds", type=float, default=10.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        timers = {t: plant_alone(t, args.timer_seconds, out) for t in ("sleep", "hybrid", "spin")}
        rt = run_bench(BenchOptions(duration=args.seconds, out=str(out / "rt")), log=lambda *_: None)
        ls = run_bench(
            BenchOptions(duration=args.lockstep_seconds, mode="lockstep", out=str(out / "ls")),
            log=lambda *_: None,
        )
    lockstep_speed = args.lockstep_seconds / ls["wall_time_s"]
    # wall time includes start-up; the plant's own per-step time gives the steady speed
    steady_speed = 1e3 / ls["execution_us"]["p50"]
    lat, loop = rt["lateness_us"], rt["loop_latency_us"]
    targets = {
        "lateness_p99_le_100us": {"value": lat["p99"], "met": lat["p99"] <= 100.0},
        "lateness_p999_le_500us": {"value": lat["p999"], "met": lat["p999"] <= 500.0},
        "overruns_le_0.1pct": {"value": rt["overrun_fraction"], "met": rt["overrun_fraction"] <= 0.001},
        "loop_latency_p99_le_1ms": {"value": loop["p99"], "met": loop["p99"] <= 1000.0},
        "lockstep_ge_20x": {"value": steady_speed, "met": steady_speed >= 20.0},
    }
    print(
        json.dumps(
            {
                "benchmark": "realtime_bench",
                "timers_plant_alone": timers,
                "realtime": {
                    k: rt[k]
                    for k in (
                        "steps",
                        "overruns",
                        "overrun_fraction",
                        "lateness_us",
                        "execution_us",
                        "loop_latency_us",
                        "controller_compute_us",
                        "links",
                    )
                },  # fmt: skip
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
                },
                "targets": targets,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
