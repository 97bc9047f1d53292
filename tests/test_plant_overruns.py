"""The plant's ``--overrun-policy stop``: reaching ``--max-overruns`` is a clean stop of a failed loop.

A real plant process in real time at 50 kHz (a 20 us period, which no Python step meets on any
host, so every step overruns), its STATE going to a real socket: it stops at the limit, records
``overrun_limit`` (a FAILED kind), writes its whole report and arrays, and exits 3, not 1.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys

import numpy as np
import pytest

from hil.realtime import health


@pytest.mark.bench
def test_overrun_limit_stops_the_plant_cleanly_with_a_failed_verdict(tmp_path):
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    me = f"127.0.0.1:{peer.getsockname()[1]}"
    command = [
        sys.executable, "-m", "plant_server.server", "--scenario", "iv_b2_fault_c", "--autostart",
        "--rate", "50000", "--duration", "1", "--overrun-policy", "stop", "--max-overruns", "5",
        "--bind", "127.0.0.1:0", "--controller", me, "--notify", me, "--out", str(tmp_path),
    ]  # fmt: skip
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    finally:
        peer.close()
    assert done.returncode == health.EXIT_LOOP_FAILED, done.stderr
    report = json.loads((tmp_path / "plant.json").read_text())
    assert report["exit_code"] == health.EXIT_LOOP_FAILED and not report["ok"]
    assert "RuntimeError" not in (report.get("error") or "") and "Traceback" not in done.stderr
    assert report["overrun_stop"] is True and report["overruns"] == 5
    limit = [e for e in report["events"] if e["kind"] == "overrun_limit"]
    assert len(limit) == 1 and limit[0]["overruns"] == 5
    assert health.classify("overrun_limit") == health.FAILED_VERDICT
    assert health.verdict(report["events"])[0] == health.FAILED_VERDICT
    # the whole report: every step up to the stop is in it, and in the arrays
    steps = report["steps"]
    assert limit[0]["step"] == steps - 1 and 5 <= steps < report["steps_planned"] == 50000
    arrays = np.load(tmp_path / "plant.npz")
    assert len(arrays["step"]) == steps and np.isfinite(arrays["truth"]).all()
    assert np.isfinite(arrays["execution_ns"]).all()
