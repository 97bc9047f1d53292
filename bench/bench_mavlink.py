"""The MAVLink path through the vehicle stand-in, real time on loopback; prints JSON.

For each control rate (default 250, 500, 1000 and 2000 Hz), the ``mavlink_no_fault`` scenario
runs for ``--seconds`` with the stand-in (DO_SET_SERVO per channel, SERVO_OUTPUT_RAW at the
control rate). Reported:
- the loop latency (plant STATE to DELIVERED, p50/p99);
- whether the path kept up, with no drops: every DO_SET_SERVO the bridge sent reached the
  vehicle, and every bench datagram arrived.

There is no pass mark: the figures are reported, and the highest rate with no drops is printed.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from hil.bench.launcher import run_bench
from hil.bench.options import BenchOptions


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--rates", type=float, nargs="+", default=[250, 500, 1000, 2000])
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for rate in args.rates:
            out = Path(tmp) / f"r{int(rate)}"
            s = run_bench(
                BenchOptions(
                    scenario="mavlink_no_fault",
                    backend="mavlink",
                    rate=rate,
                    duration=args.seconds,
                    out=str(out),
                    rerun="off",
                    record=False,
                ),
                log=lambda *_: None,
            )
            bridge = json.loads((out / "bridge.json").read_text())["mavlink"]
            vehicle = s["vehicle"]
            expected_servo_commands = 3 * bridge["commands_sent"] + 3  # + the confirmed trims at start
            dropped = sum(link["lost"] for link in s["links"].values())
            rows.append(
                {
                    "rate_hz": rate,
                    "loop_latency_us": s["loop_latency_us"],
                    "lateness_us": s["lateness_us"],
                    "steps": s["steps"],
                    "commands_sent": bridge["commands_sent"],
                    "vehicle_do_set_servo": vehicle["do_set_servo"],
                    "feedback_received": bridge["feedback_received"],
                    "bench_datagrams_dropped": dropped,
                    "stale_states_discarded": s["links"]["state"]["discarded"],
                    "no_drops": vehicle["do_set_servo"] == expected_servo_commands and dropped == 0,
                    "time_outside_bound_s": s["tracking"]["time_outside_bound_s"],
                }
            )
    best = max((r["rate_hz"] for r in rows if r["no_drops"]), default=None)
    print(
        json.dumps(
            {"benchmark": "mavlink_stand_in", "rows": rows, "highest_rate_without_drops_hz": best}, indent=2
        )
    )


if __name__ == "__main__":
    main()
