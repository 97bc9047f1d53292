"""The netem proxy's timing on loopback; prints JSON.

A paced sender offers ``--rate`` packets/s (default 1000) for ``--seconds`` through a proxy
process to a receiver in this process, three ways in one run:
- ``direct``: no proxy (the baseline path);
- ``zero``: the proxy with an empty spec;
- ``delay``: the proxy asked for ``delay 20ms``.

Reported: the one-way latency of each path (receive time minus the send time stamped in the
packet, same clock), the added delay (delay path minus direct), and the proxy's own
scheduling error (release time minus due time). Targets: mean added delay within 50 us of
20 ms; scheduling error p99 <= 200 us; at most 100 us added median with zero delay.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hil.bench.options import free_ports


def _receive(port_queue, n: int, path: str) -> None:
    """Receiver process: stamps each packet on arrival (CLOCK_MONOTONIC is shared by processes)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    sock.bind(("127.0.0.1", 0))
    port_queue.put(sock.getsockname()[1])
    sock.settimeout(2.0)
    got = np.full(n, np.nan)
    for _ in range(n):
        try:
            data = sock.recv(64)
        except TimeoutError:
            break
        k, sent = struct.unpack("<Iq", data)
        got[k] = time.monotonic_ns() - sent
    np.save(path, got / 1e3)


def path_latency(
    rate: float, seconds: float, spec: str | None, tmp: Path, name: str
) -> tuple[np.ndarray, dict | None]:
    """One-way latency (us) of ``n`` paced packets, direct (spec None) or through a proxy."""
    n = int(rate * seconds)
    queue = multiprocessing.Queue()
    result = tmp / f"{name}.npy"
    receiver = multiprocessing.Process(target=_receive, args=(queue, n, str(result)))
    receiver.start()
    port = queue.get(timeout=30)
    proc, target, report = (None, ("127.0.0.1", port), None) if spec is None else proxy(spec, port, tmp, name)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    start = time.perf_counter()
    for k in range(n):
        due = start + k / rate
        while time.perf_counter() < due:
            pass
        sender.sendto(struct.pack("<Iq", k, time.monotonic_ns()), target)
    receiver.join(60)
    schedule = None
    if proc is not None:
        proc.terminate()
        proc.wait(10)
        schedule = json.loads(report.read_text())["schedule_error_us"]
    return np.load(result), schedule


def proxy(spec: str, forward_port: int, tmp: Path, name: str):
    port = free_ports(1)[0]
    report = tmp / f"{name}.json"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "netem_proxy.proxy",
            "--listen",
            f"127.0.0.1:{port}",
            "--forward",
            f"127.0.0.1:{forward_port}",
            "--report",
            str(report),
            *spec.split(),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    proc.stdout.readline()
    return proc, ("127.0.0.1", port), report


def stats(x: np.ndarray) -> dict:
    x = x[np.isfinite(x)]
    return {
        "n": int(x.size),
        "mean": float(x.mean()),
        "p50": float(np.median(x)),
        "p99": float(np.percentile(x, 99)),
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--seconds", type=float, default=10.0)
    args = parser.parse_args()
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name, spec in (("direct", None), ("zero", ""), ("delay", "delay 20ms")):
            latency, schedule = path_latency(args.rate, args.seconds, spec, tmp, name)
            out[name] = stats(latency)
            if schedule is not None:
                out[name]["proxy_schedule_error_us"] = schedule
    added = out["delay"]["mean"] - out["direct"]["mean"]
    zero_added = out["zero"]["p50"] - out["direct"]["p50"]
    schedule_p99 = out["delay"]["proxy_schedule_error_us"]["p99"]
    print(
        json.dumps(
            {
                "benchmark": "netem_proxy",
                "rate_pps": args.rate,
                "paths_us": out,
                "targets": {
                    "mean_added_delay_within_50us_of_20ms": {
                        "value_us": added,
                        "met": abs(added - 20000) <= 50,
                    },
                    "schedule_error_p99_le_200us": {"value_us": schedule_p99, "met": schedule_p99 <= 200},
                    "zero_delay_adds_le_100us_median": {"value_us": zero_added, "met": zero_added <= 100},
                },
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
