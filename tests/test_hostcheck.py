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

import numpy as np
import pytest
from host_load import EXIT_S

from hil.cli import main
from hil.realtime.timing import STALL_MS, percentiles
from host_check.check import describe, host_check, timer_probe


@pytest.mark.cli
def test_a_spin_probe_sees_the_time_it_was_stopped():
    proc = subprocess.Popen(
        [sys.executable, "-m", "host_check.check", "--probe", "spin", "--seconds", "1.5"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        assert proc.stderr.readline().startswith(b"probing: spin")  # its loop has started
        time.sleep(0.3)
        os.kill(proc.pid, signal.SIGSTOP)
        time.sleep(0.15)
        os.kill(proc.pid, signal.SIGCONT)
        out, _ = proc.communicate(timeout=EXIT_S)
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


class FakeClock:
    """``time`` for the probe: a sleep returns ``overshoot_ns`` late, once ``stall_ns`` late."""

    def __init__(self, overshoot_ns: int, stall_at_sleep: int, stall_ns: int) -> None:
        self.now, self.sleeps = 0, 0
        self.overshoot_ns, self.stall_at_sleep, self.stall_ns = overshoot_ns, stall_at_sleep, stall_ns

    def monotonic_ns(self) -> int:
        return self.now

    def sleep(self, seconds: float) -> None:
        late = self.stall_ns if self.sleeps == self.stall_at_sleep else self.overshoot_ns
        self.now += round(seconds * 1e9) + late
        self.sleeps += 1


def test_the_timer_probe_measures_each_wake_up_against_its_own_deadline(monkeypatch):
    """1 ms period, 100 wake-ups; every sleep returns 30 us late, the one of step 20 15 ms late.
    On the absolute schedule steps 21-34 are then 14, 13, ..., 1 ms late without sleeping, step 35
    is on time, and steps 36-99 are 30 us late again (84 wake-ups at 30 us in all)."""
    import host_check.check as hostcheck

    monkeypatch.setattr(hostcheck, "time", FakeClock(30_000, stall_at_sleep=20, stall_ns=15_000_000))
    result = timer_probe(0.1, period_us=1000.0)
    assert result["wake_ups"] == 100
    # sorted: 0, 30 (x84), 1000, 2000, ..., 14000, 15000; numpy's linear interpolation between ranks
    expected = {"p50": 30.0, "p99": 14010.0, "p999": 14901.0, "max": 15000.0}
    assert result["lateness_us"] == pytest.approx(expected)
    assert result["late_over_10ms"] == 5  # 15, 14, 13, 12 and 11 ms; 10 ms is not over STALL_MS
    assert STALL_MS == 10.0


def test_percentiles_of_a_known_sample():
    """1..1000 (shuffled, with NaN and infinities mixed in, which are dropped): the linear
    interpolation at rank q (n - 1) gives p50 = 500.5, p90 = 900.1, p99 = 990.01, p999 = 999.001."""
    sample = np.random.default_rng(1).permutation(np.concatenate([np.arange(1.0, 1001.0), [np.nan, np.inf]]))
    got = percentiles(np.append(sample, -np.inf), ("p50", "p90", "p99", "p999", "max"))
    assert got == pytest.approx({"p50": 500.5, "p90": 900.1, "p99": 990.01, "p999": 999.001, "max": 1000.0})
    assert percentiles(np.array([np.nan]), ("p50", "max")) == {"p50": None, "max": None}


def test_the_cli_prints_json_and_refuses_a_bad_length(capsys):
    assert main(["host-check", "--seconds", "0.1", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert {"spin", "timer", "longest_stall_ms", "fit_for_1khz", "steal_fraction"} <= result.keys()
    assert main(["host-check", "--seconds", "0"]) == 2
    assert "--seconds" in capsys.readouterr().err
