"""Floods at the running bench: memory and lateness of the plant; prints JSON.

- ``ports``: during a real-time run of the demo (the whole bench), one junk datagram from each of
  ``--ports-total`` (default 1,000,000) source addresses: every free port of 127.0.0.1 from 1024
  to 65535 in turn, again and again (a host has 64,511 ports, so each is reused about 16 times,
  always after all the others: a table that never forgets would hold every one). Reported: the
  plant's resident memory before and after (/proc), and how the datagrams were counted.
  Target: the plant grows by less than 2 MB.
- ``rate``: ``--datagrams`` (default 100,000) valid-looking DELIVERED datagrams (CRC-valid, for
  steps the plant has not reached, random sequence numbers) from 64 local ports at this process's
  maximum rate, during a real-time run of the demo, against a clean run of the same length.
  Reported: plant lateness p99 (and max) of both runs, watchdog events, and the counters.
  Targets: lateness p99 within 2 x of the clean run; no watchdog event.

The flood senders run on the CPUs other than the plant's (the bench pins the plant to the first).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hil.bench.launcher import Bench
from hil.bench.options import BenchOptions
from hil.io.protocol import FIELDS, ControlCode, MessageType, encode


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


CPUS = sorted(os.sched_getaffinity(0))


def _start(seconds: float, out: Path) -> Bench:
    """A real-time run of the demo, started; this process then moves off the plant's CPU (the
    bench pins the plant to the first CPU, from this process's CPUs, so only after it started)."""
    os.sched_setaffinity(0, set(CPUS))
    bench = Bench(BenchOptions(duration=seconds, out=str(out), rerun="off", record=False))
    bench.start()
    bench.control(ControlCode.START)
    if len(CPUS) > 1:
        os.sched_setaffinity(0, set(CPUS[1:]))
    return bench


def _finish(bench: Bench) -> dict:
    bench.control(ControlCode.STOP, seq=5)
    bench.wait()
    return bench.collect()


def _report(out: Path) -> dict:
    return json.loads((out / "plant.json").read_text())


def ports(total: int, tmp: Path, idle_s: float) -> dict:
    out = tmp / "ports"
    bench = _start(3600.0, out)
    pid = bench.procs["plant"].pid
    time.sleep(1.5)
    at_start = rss_mb(pid)
    time.sleep(idle_s)  # the control: how much the running plant grows with no flood at all
    before = rss_mb(pid)
    samples = {}
    junk = np.random.default_rng(1).bytes(156)
    target = bench.address("plant")
    sent, distinct, port = 0, set(), 1024
    start = time.monotonic()
    while sent < total:
        socks = []
        for _ in range(1000):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                s.bind(("127.0.0.1", port))
                socks.append(s)
            except OSError:
                s.close()
            port = port + 1 if port < 65535 else 1024
        for s in socks:
            if sent < total:
                try:
                    s.sendto(junk, target)
                    sent += 1
                    distinct.add(s.getsockname()[1])
                except OSError:
                    pass
            s.close()
        if sent >= 100_000 and "100000" not in samples:
            samples["100000"] = rss_mb(pid)
    took = time.monotonic() - start
    time.sleep(1.0)
    after = rss_mb(pid)
    summary = _finish(bench)
    report = _report(out)
    link = summary["links"]["delivered"]
    return {
        "datagrams": sent,
        "distinct_ports": len(distinct),
        "seconds": took,
        "plant_rss_mb": {
            "at_start": at_start,
            "before": before,
            "idle_growth": before - at_start,
            "idle_s": idle_s,
            "after_100000": samples.get("100000"),
            "after": after,
            "growth": after - before,
            "growth_after_the_first_100000": after - samples.get("100000", before),
        },
        "plant_rejected": link["rejected"],
        "plant_rejected_by_reason": {r: n for r, n in link["rejected_by_reason"].items() if n},
        "plant_rate_limited": report.get("rate_limited", 0),
        "delivered": {k: link[k] for k in ("sent", "received", "lost", "discarded", "resynchronised")},
        "events": {
            kind: sum(1 for e in summary["events"] if e["kind"] == kind)
            for kind in {e["kind"] for e in summary["events"]}
        },
        "counted_fraction": (link["rejected"] + report.get("rate_limited", 0)) / sent,
        "steps": summary["steps"],
    }


def _valid_looking(n: int) -> list[bytes]:
    rng = np.random.default_rng(2)
    values = np.zeros((len(FIELDS[MessageType.DELIVERED]), 3))
    return [
        encode(MessageType.DELIVERED, int(rng.integers(1 << 32)), 10**7 + i, 0, values=values)
        for i in range(n)
    ]


def _run(seconds: float, out: Path, datagrams: int) -> tuple[dict, dict]:
    bench = _start(seconds, out)
    time.sleep(1.0)
    flood = {}
    if datagrams:
        socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(64)]
        payloads = _valid_looking(4096)
        target = bench.address("plant")
        start = time.monotonic()
        for i in range(datagrams):
            try:
                socks[i % 64].sendto(payloads[i % 4096], target)
            except OSError:
                pass
        took = time.monotonic() - start
        for s in socks:
            s.close()
        flood = {"datagrams": datagrams, "seconds": took, "offered_per_s": datagrams / took}
    bench.wait()
    summary = bench.collect()
    return summary, flood


def rate(datagrams: int, seconds: float, tmp: Path) -> dict:
    clean, _ = _run(seconds, tmp / "clean", 0)
    flooded, flood = _run(seconds, tmp / "flood", datagrams)
    report = _report(tmp / "flood")

    def watchdogs(summary: dict) -> int:
        return sum(1 for e in summary["events"] if e["kind"] == "watchdog")

    link = flooded["links"]["delivered"]
    return {
        **flood,
        "lateness_us": {"clean": clean["lateness_us"], "flood": flooded["lateness_us"]},
        "watchdog_events": {"clean": watchdogs(clean), "flood": watchdogs(flooded)},
        "steps": {"clean": clean["steps"], "flood": flooded["steps"]},
        "plant_rejected_by_reason": {r: n for r, n in link["rejected_by_reason"].items() if n},
        "plant_rate_limited": report.get("rate_limited", 0),
        "plant_received": link["received"],
        "bridge_sent": link["sent"],
        "verdict": {"clean": clean.get("verdict"), "flood": flooded.get("verdict")},
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--case", choices=("ports", "rate", "all"), default="all")
    p.add_argument("--ports-total", type=int, default=1_000_000)
    p.add_argument("--idle-s", type=float, default=25.0, help="ports: the no-flood control interval (s)")
    p.add_argument("--datagrams", type=int, default=100_000)
    p.add_argument("--seconds", type=float, default=4.0, help="length of each run of the rate case")
    args = p.parse_args(argv)
    result: dict = {"benchmark": "floods"}
    targets = {}
    with tempfile.TemporaryDirectory(prefix="bench-floods-") as tmp:
        if args.case in ("ports", "all"):
            r = result["ports"] = ports(args.ports_total, Path(tmp), args.idle_s)
            growth = r["plant_rss_mb"]["growth"]
            targets["ports_plant_growth_lt_2MB"] = {"value": growth, "met": growth < 2.0}
        if args.case in ("rate", "all"):
            r = result["rate"] = rate(args.datagrams, args.seconds, Path(tmp))
            p99 = {k: v["p99"] for k, v in r["lateness_us"].items()}
            targets["rate_lateness_p99_within_2x"] = {
                "value": p99["flood"] / p99["clean"] if p99["clean"] else None,
                "met": p99["flood"] <= 2 * p99["clean"],
            }
            targets["rate_no_watchdog_event"] = {
                "value": r["watchdog_events"]["flood"],
                "met": r["watchdog_events"]["flood"] == 0,
            }
    result["targets"] = targets
    json.dump(result, sys.stdout, indent=2, default=float)
    print()


if __name__ == "__main__":
    main()
