"""`hil host-check`: the machine's own stalls, measured by probes that run alone.

- a spin probe stopped for 150 ms (SIGSTOP, as a preempted vCPU is) reports a stall that long;
- the whole check's figures are consistent with each other and its verdict follows them;
- the CLI prints them, and refuses a bad length.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from hil.cli import main
from hil.hostcheck import describe, host_check, timer_probe
from hil.realtime import STALL_MS


@pytest.mark.cli
def test_a_spin_probe_sees_the_time_it_was_stopped():
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil.hostcheck", "--probe", "spin", "--seconds", "1.5"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        assert proc.stderr.readline().startswith(b"probing: spin")  # its loop has started
        time.sleep(0.3)
        os.kill(proc.pid, signal.SIGSTOP)
        time.sleep(0.15)
        os.kill(proc.pid, signal.SIGCONT)
        out, _ = proc.communicate(timeout=30)
    finally:
        proc.kill()
    result = json.loads(out)
    assert result["longest_ms"] >= 145.0  # the 150 ms it was stopped (a host stall may add to it)
    assert result["gaps_over_10ms"] >= 1
    assert result["lost_fraction"] >= 0.145 / 1.5
    assert result["longest_gaps_ms"][0] == round(result["longest_ms"], 3)


def test_the_checks_figures_are_consistent_and_its_verdict_follows_them():
    result = host_check(0.3)
    assert result["cpus"] == sorted(os.sched_getaffinity(0))
    assert set(result["spin"]) == {str(c) for c in result["cpus"]}
    for s in result["spin"].values():
        assert s["gaps_over_10ms"] <= s["gaps_over_1ms"] <= s["gaps"]
        assert s["longest_gaps_ms"] == sorted(s["longest_gaps_ms"], reverse=True)
        assert 0.0 <= s["lost_fraction"] <= 1.0 and s["reads"] > 1000
        assert abs(s["seconds"] - 0.3) < 0.05 + s["longest_ms"] / 1e3
    assert result["timer"]["wake_ups"] == 300
    longest = max(
        [s["longest_ms"] for s in result["spin"].values()] + [result["timer"]["lateness_us"]["max"] / 1e3]
    )
    assert result["longest_stall_ms"] == longest
    assert result["fit_for_1khz"] == (longest < STALL_MS)
    text = describe(result)
    assert ("NOT fit" in text) == (not result["fit_for_1khz"])


def test_the_timer_probe_counts_every_wake_up():
    result = timer_probe(0.05, period_us=500.0)
    assert result["wake_ups"] == 100
    lateness = result["lateness_us"]
    assert lateness["p50"] <= lateness["p99"] <= lateness["p999"] <= lateness["max"]


def test_the_cli_prints_json_and_refuses_a_bad_length(capsys):
    assert main(["host-check", "--seconds", "0.1", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert {"spin", "timer", "longest_stall_ms", "fit_for_1khz", "steal_fraction"} <= result.keys()
    assert main(["host-check", "--seconds", "0"]) == 2
    assert "--seconds" in capsys.readouterr().err
