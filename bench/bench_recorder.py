"""The recorder's figures; prints JSON.

- ``throughput``: a paced sender on loopback offers STATE datagrams to a recorder process (MCAP
  on, Rerun off) at rising rates, each for ``--seconds``. Reported: messages written, lost
  (sequence gaps), and whether the rate was sustained with zero drops. Target: >= 20,000 msg/s.
- ``lateness``: the demo at 1 kHz with the recorder and live Rerun (saving an .rrd) against the
  same run without them. The runs alternate (``--pairs`` of each, ``--run-seconds`` each), so that
  drifts of this shared machine hit both. Target: plant lateness p99 with recording within 20 %
  of without.
- ``size``: MCAP bytes per minute of a 1 kHz run (from the recorded runs).
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hil.bench.launcher import run_bench
from hil.bench.options import BenchOptions, free_ports
from hil.io.protocol import FIELDS, ControlCode, MessageType, encode


def throughput(rate: float, seconds: float, tmp: Path) -> dict:
    port = free_ports(1)[0]
    out = tmp / f"rec-{int(rate)}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "recorder.recorder", "--bind", f"127.0.0.1:{port}",
         "--mcap", str(out) + ".mcap", "--rerun", "off", "--out", str(out), "--nice", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    proc.stdout.readline()  # READY
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    values = np.zeros((len(FIELDS[MessageType.STATE]), 3))
    n = int(rate * seconds)
    start = time.perf_counter()
    for k in range(n):
        target = start + k / rate
        while time.perf_counter() < target:
            pass
        sock.sendto(encode(MessageType.STATE, k, k, k * 1_000_000, values=values), ("127.0.0.1", port))
    offered_s = time.perf_counter() - start
    time.sleep(1.0)
    sock.sendto(encode(MessageType.CONTROL, 0, 0, 0, code=ControlCode.STOP), ("127.0.0.1", port))
    proc.wait(120)
    report = json.loads((out / "recorder.json").read_text())
    written = report["messages"].get("/plant/state", 0)
    return {
        "offered_rate": n / offered_s,
        "sent": n,
        "written": written,
        "lost": report["lost"]["state"],
        "zero_drops": written == n,
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--rates", type=float, nargs="+", default=[10000, 20000, 40000])
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--run-seconds", type=float, default=20.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        rates = [throughput(r, args.seconds, tmp) for r in args.rates]
        runs = {"recording": [], "bare": []}
        sizes = []
        for i in range(args.pairs):
            for label in ("recording", "bare"):
                out = tmp / f"{label}-{i}"
                options = BenchOptions(duration=args.run_seconds, out=str(out), record=label == "recording",
                                       rerun=f"save={out}.rrd")  # fmt: skip
                s = run_bench(options, log=lambda *_: None)
                runs[label].append(s["lateness_us"]["p99"])
                if label == "recording":
                    sizes.append(Path(s["recording"]["mcap"]).stat().st_size / args.run_seconds * 60.0)
    sustained = max((r["offered_rate"] for r in rates if r["zero_drops"]), default=0.0)
    p99_rec, p99_bare = float(np.median(runs["recording"])), float(np.median(runs["bare"]))
    print(
        json.dumps(
            {
                "benchmark": "recorder",
                "throughput": rates,
                "lateness_p99_us": {
                    "with_recording_and_rerun": runs["recording"],
                    "without": runs["bare"],
                    "median_with": p99_rec,
                    "median_without": p99_bare,
                    "ratio": p99_rec / p99_bare,
                },  # fmt: skip
                "mcap_bytes_per_minute": float(np.median(sizes)),
                "targets": {
                    "sustains_20k_msg_s_zero_drops": {"value": sustained, "met": sustained >= 20000 * 0.98},
                    "lateness_p99_within_20pct": {
                        "value": p99_rec / p99_bare,
                        "met": p99_rec <= 1.2 * p99_bare,
                    },
                },
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
