"""Robustness figures of the running bench; prints JSON.

- ``flood``: with a key, ``--datagrams`` (default 100,000) random, mutated, truncated and forged
  DELIVERED datagrams at the plant during a real-time run of the demo, against a clean run of the
  same length. Reported: crashes (a process not exiting 0), datagrams accepted from the flood
  (the plant's received count beyond what the bridge sent), and lateness p99 of both runs.
  Target: 0 crashes, 0 accepted, lateness p99 within 2 x of the clean run.
- ``kill``: kill -9 of the controller, the bridge and the recorder in turn, and how long until the
  first peer records it. Target: at most 100 ms.
- ``soak``: ``--soak-seconds`` (default 600) of the full stack at 1 kHz. Reported: memory growth
  of each process from ready to the end of the run, overruns, and drift (the last step's lateness).
  Targets: growth < 5 MB, overruns <= 0.1 %, drift <= one step.
"""

from __future__ import annotations

import argparse
import json
import socket
import tempfile
import time
from pathlib import Path

import numpy as np

from hil.bench.launcher import Bench, run_bench
from hil.bench.options import BenchOptions
from hil.io.protocol import ControlCode, MessageType, encode


def flood(datagrams: int, seconds: float, tmp: Path) -> dict:
    key = tmp / "key"
    key.write_text("robustness benchmark key")
    clean = run_bench(
        BenchOptions(duration=seconds, out=str(tmp / "clean"), rerun="off", key_file=str(key)),
        log=lambda *_: None,
    )
    bench = Bench(BenchOptions(duration=seconds, out=str(tmp / "flood"), rerun="off", key_file=str(key)))
    bench.start()
    bench.control(ControlCode.START)
    time.sleep(0.5)
    forged = encode(MessageType.DELIVERED, 1, 100, 0, values=np.full((5, 3), 1e9), key=b"x" * 32)
    rng = np.random.default_rng(1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rate = datagrams / (seconds - 1.0)
    start = time.perf_counter()
    for i in range(datagrams):
        kind = i % 4
        if kind == 0:
            data = rng.bytes(int(rng.integers(0, 300)))
        elif kind == 1:
            b = bytearray(forged)
            b[int(rng.integers(len(b)))] ^= int(rng.integers(1, 256))
            data = bytes(b)
        elif kind == 2:
            data = forged[: int(rng.integers(len(forged)))]
        else:
            data = forged
        sock.sendto(data, bench.address("plant"))
        due = start + (i + 1) / rate
        while time.perf_counter() < due:
            pass
    bench.wait()
    s = bench.collect()
    applied = np.load(tmp / "flood" / "plant.npz")["applied"]
    delivered = s["links"]["delivered"]
    report = json.loads((tmp / "flood" / "plant.json").read_text())
    return {
        "datagrams": datagrams,
        "offered_per_s": rate,
        "crashes": sum(1 for p in s["processes"].values() if p["exit_code"] != 0),
        "accepted_from_flood": delivered["received"] - delivered["sent"] + delivered["lost"],
        "rejected": delivered["rejected"],
        "rate_limited": report.get("rate_limited", 0),
        "forged_torque_applied": bool(np.abs(applied).max() >= 1e8),
        "steps": s["steps"],
        "lateness_p99_us": {"flood": s["lateness_us"]["p99"], "clean": clean["lateness_us"]["p99"]},
        "overruns": {"flood": s["overruns"], "clean": clean["overruns"]},
    }


def kill(tmp: Path) -> dict:
    out = {}
    first = {
        "controller": ("bridge", "controller_silent"),
        "bridge": ("plant", "watchdog"),
        "recorder": ("launcher", "recorder_died"),
    }
    for victim, (process, kind) in first.items():
        bench = Bench(BenchOptions(duration=2.0, out=str(tmp / f"kill-{victim}"), rerun="off"))
        bench.start()
        bench.control(ControlCode.START)
        time.sleep(0.8)
        killed = time.time_ns()
        bench.procs[victim].kill()
        bench.wait()
        s = bench.collect()
        found = [e for e in s["events"] if e["process"] == process and e["kind"] == kind]
        out[victim] = {
            "detected_by": process,
            "event": kind,
            "detection_ms": (found[0]["wall_time_ns"] - killed) / 1e6 if found else None,
        }
    return out


def soak(seconds: float, tmp: Path) -> dict:
    s = run_bench(
        BenchOptions(duration=seconds, out=str(tmp / "soak"), rerun=f"save={tmp}/soak.rrd"),
        log=lambda *_: None,
    )
    growth = {n: p["rss_mb_at_end_of_run"] - p["rss_mb_at_ready"] for n, p in s["processes"].items()}
    return {
        "seconds": seconds,
        "steps": s["steps"],
        "memory_growth_mb": growth,
        "overruns": s["overruns"],
        "overrun_fraction": s["overrun_fraction"],
        "drift_us": s["drift_us"],
        "final_lateness_us": s["final_lateness_us"],
        "lateness_us": s["lateness_us"],
        "time_outside_bound_s": s["tracking"]["time_outside_bound_s"],
        "recording_lost": (s.get("recording") or {}).get("lost"),
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--datagrams", type=int, default=100_000)
    parser.add_argument("--flood-seconds", type=float, default=20.0)
    parser.add_argument("--soak-seconds", type=float, default=600.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        f = flood(args.datagrams, args.flood_seconds, tmp)
        k = kill(tmp)
        s = soak(args.soak_seconds, tmp)
    p99 = f["lateness_p99_us"]
    detections = [v["detection_ms"] for v in k.values()]
    targets = {
        "flood_0_crashes_0_accepted": {
            "value": [f["crashes"], f["accepted_from_flood"]],
            "met": f["crashes"] == 0 and f["accepted_from_flood"] == 0,
        },
        "flood_lateness_p99_within_2x": {
            "value": p99["flood"] / p99["clean"],
            "met": p99["flood"] <= 2 * p99["clean"],
        },
        "kill_detection_le_100ms": {
            "value": detections,
            "met": all(d is not None and d <= 100 for d in detections),
        },
        "soak_memory_growth_lt_5MB": {
            "value": s["memory_growth_mb"],
            "met": all(v < 5 for v in s["memory_growth_mb"].values()),
        },
        "soak_overruns_le_0.1pct": {"value": s["overrun_fraction"], "met": s["overrun_fraction"] <= 0.001},
        "soak_drift_le_one_step": {"value": s["drift_us"], "met": s["drift_us"] <= 1000.0},
    }
    print(
        json.dumps(
            {"benchmark": "robustness", "flood": f, "kill": k, "soak": s, "targets": targets}, indent=2
        )
    )


if __name__ == "__main__":
    main()
