"""Does slowing the clock buy margin on a noisy host? The demo at several time scales; prints JSON.

The full stack (plant, controller, bridge with BLDC servos, recorder writing MCAP; no Rerun) runs
the demo for ``--seconds`` of simulated time at each ``--scales`` value, interleaved over
``--repeats`` rounds so that the host's noise falls on every scale alike. A host check runs
first. For each scale: the overrun fraction, lateness p99 (wall time), the longest stall in
simulated time (``hil.bench.summary.longest_stall_ms``), and the time outside the prescribed bound.

A wall stall of T costs ``S T`` of simulated time at scale ``S``; this measures how much of the
bound that buys back on this machine.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from hil.bench.launcher import run_bench
from hil.bench.options import BenchOptions
from host_check.check import host_check


def one_run(scale: float, seconds: float, out: Path) -> dict:
    s = run_bench(
        BenchOptions(duration=seconds, time_scale=scale, out=str(out), rerun="off"), log=lambda *_: None
    )
    return {
        "overrun_fraction": s["overrun_fraction"],
        "lateness_p99_us": s["lateness_us"]["p99"],
        "longest_stall_ms": s["longest_stall_ms"],
        "torque_age_p99_ms": s["torque_age_ms"]["p99"],
        "time_outside_bound_s": s["tracking"]["time_outside_bound_s"],
        "failsafe_events": len(s["failsafe_events"]),
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per run")
    parser.add_argument("--scales", type=float, nargs="+", default=[1.0, 0.5, 0.25])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--host-seconds", type=float, default=3.0)
    args = parser.parse_args()
    host = host_check(args.host_seconds)
    runs: dict[float, list[dict]] = {s: [] for s in args.scales}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            for scale in args.scales:
                runs[scale].append(one_run(scale, args.seconds, Path(tmp) / f"s{scale}-r{r}"))

    def median(scale, key):
        return float(np.median([run[key] for run in runs[scale]]))

    table = {
        str(scale): {
            "runs": runs[scale],
            "median": {key: median(scale, key) for key in runs[scale][0]},
            "runs_inside_bound": sum(run["time_outside_bound_s"] == 0.0 for run in runs[scale]),
        }
        for scale in args.scales
    }
    print(
        json.dumps(
            {
                "benchmark": "time_scale",
                "simulated_s_per_run": args.seconds,
                "repeats": args.repeats,
                "host": {
                    "longest_stall_ms": host["longest_stall_ms"],
                    "fit_for_1khz": host["fit_for_1khz"],
                    "lost_fraction": {c: s["lost_fraction"] for c, s in host["spin"].items()},
                },
                "scales": table,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
