"""The MAVLink bridge on a stock ArduPilot, measured against the stand-in (no real ArduPilot runs
here); prints JSON. The three targets of docs/mavlink.md:

1. **End to end** on stock ArduPlane parameters plus ``SERVOn_FUNCTION`` = 1 on the controlled
   outputs, at the rate the vehicle grants: real time and lockstep, ``--seconds`` each; the vehicle
   rate, the echo delay, the time outside the prescribed bound. Also at ``SCHED_LOOP_RATE`` = 400
   with a 250 Hz control rate (one command per step).
2. **kill -9 of the bridge**: seconds until the vehicle's outputs follow the pilot's RC input
   (``rc_override``, by ArduPilot's own RC_OVERRIDE_TIME); target 3.5 s. And whether DO_SET_SERVO
   outputs still hold 5 s later (they should: that is why it is not the default).
3. **Vehicle killed and restarted**, UDP and TCP: ms to the failsafe (target 150) and ms from the
   vehicle's first heartbeat to the resumed feedback (target 2000), ``--trials`` each.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hil.bench.launcher import run_bench
from hil.bench.options import BenchOptions
from servo_bridge.mavlink_testing import Client, StandIn, drive, make_servos, parameter_file_for, vehicle_file


def end_to_end(tmp: Path, seconds: float) -> list[dict]:
    rows = []
    cases = [
        ("realtime", None, []),
        ("lockstep", None, []),
        ("realtime", 250.0, ["--param", "SCHED_LOOP_RATE=400"]),
    ]
    for i, (mode, rate, args) in enumerate(cases):
        out = tmp / f"e2e{i}"
        s = run_bench(
            BenchOptions(
                scenario="mavlink_no_fault",
                backend="mavlink",
                mode=mode,
                rate=rate,
                duration=seconds,
                out=str(out),
                rerun="off",
                record=False,
                vehicle_args=args,
            ),
            log=lambda *_: None,
        )
        m = s["mavlink"]
        rows.append(
            {
                "mode": mode,
                "vehicle_params": args or "stock + SERVO9..11_FUNCTION=1",
                "control_rate_hz": m["control_rate_hz"],
                "vehicle_rate_hz": m["vehicle_rate_hz"],
                "command_every_steps": m["command_every_steps"],
                "streams": m["streams"],
                "echo_delay": m["echo_delay"],
                "link_losses": m["link_losses"],
                "steps": s["steps"],
                "time_outside_bound_s": s["tracking"]["time_outside_bound_s"],
                "peak_error_rad": s["tracking"]["peak_error_rad"],
                "verdict_events": sorted({e["kind"] for e in s["events"]}),
            }
        )
    return rows


def _outputs(client: Client) -> tuple:
    return tuple(client.output(n) for n in (9, 10, 11))


def bridge_kill(tmp: Path, trials: int) -> dict:
    pilot = ["--rc", "9=1600", "--rc", "10=1600", "--rc", "11=1600"]
    back = []
    for k in range(trials):
        vehicle = StandIn("--params", parameter_file_for(tmp), *pilot)
        try:
            bridge = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "servo_bridge.mavlink_testing",
                    vehicle.device,
                    "30",
                    "standin",
                    str(tmp / f"k{k}"),
                ],
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
                text=True,
            )
            assert bridge.stdout.readline().startswith("DRIVING")
            client = Client(vehicle.device)
            time.sleep(1.0)
            bridge.kill()
            killed = time.monotonic()
            bridge.wait(10)
            while _outputs(client) != (1600, 1600, 1600) and time.monotonic() - killed < 10:
                time.sleep(0.01)
            back.append(time.monotonic() - killed)
            client.close()
        finally:
            vehicle.stop()
    held = None
    vehicle = StandIn("--params", parameter_file_for(tmp))
    try:
        path = vehicle_file(tmp, command='"do_set_servo"')
        bridge = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "servo_bridge.mavlink_testing",
                vehicle.device,
                "30",
                path,
                str(tmp / "h"),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        assert bridge.stdout.readline().startswith("DRIVING")
        client = Client(vehicle.device)
        time.sleep(1.0)
        bridge.kill()
        bridge.wait(10)
        time.sleep(0.2)
        first = _outputs(client)
        time.sleep(5.0)
        held = _outputs(client) == first and first != (1500, 1500, 1500)
        client.close()
    finally:
        vehicle.stop()
    return {
        "rc_override_seconds_to_pilot_input": back,
        "target_s": 3.5,
        "met": all(b < 3.5 for b in back),
        "do_set_servo_holds_5_s_after_kill_9": held,
    }


def vehicle_restart(tmp: Path, kind: str, trials: int) -> dict:
    rows = []
    for k in range(trials):
        vehicle = StandIn("--params", parameter_file_for(tmp), kind=kind)
        servos, node = make_servos(vehicle.device, tmp / f"{kind}{k}")
        try:
            drive(servos, 0.5)
            killed = time.monotonic()
            vehicle.kill()
            steps = drive(servos, 2.0, t0=0.5, until=lambda s=servos: s.in_failsafe)
            failsafe_ms = (next(r[0] for r in steps if r[2]) - killed) * 1e3
            vehicle.start()
            drive(servos, 8.0, t0=2.5, until=lambda s=servos: not s.in_failsafe)
            rec = [e for e in node.events if e["kind"] == "vehicle_link_recovered"]
            rows.append(
                {
                    "failsafe_ms": failsafe_ms,
                    "worst_step_gap_ms": max(r[1] for r in steps) * 1e3,
                    "resumed_after_heartbeat_ms": rec[0]["after_heartbeat_ms"] if rec else None,
                    "reconnects": servos.link.reconnects,
                }
            )
        finally:
            servos.close()
            vehicle.stop()
    return {
        "trials": rows,
        "failsafe_target_ms": 150,
        "resume_target_ms": 2000,
        "met": all(
            r["failsafe_ms"] < 150
            and r["resumed_after_heartbeat_ms"] is not None
            and r["resumed_after_heartbeat_ms"] < 2000
            for r in rows
        ),
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=4.0, help="end-to-end run length")
    parser.add_argument("--trials", type=int, default=3, help="kill and restart trials")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as name:
        tmp = Path(name)
        result = {
            "benchmark": "mavlink_stock_vehicle_stand_in",
            "end_to_end": end_to_end(tmp, args.seconds),
            "bridge_kill_9": bridge_kill(tmp, args.trials),
            "vehicle_restart": {kind: vehicle_restart(tmp, kind, args.trials) for kind in ("udp", "tcp")},
        }
    print(json.dumps(result, indent=2, default=float))


if __name__ == "__main__":
    main()
