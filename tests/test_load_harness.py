"""The loaded-machine harness (``--load-cpus``, tests/conftest.py): its busy loops load a CPU each,
and they do not outlive the test session, even one killed with SIGKILL (no hook runs then)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
from conftest import BUSY_LOOP, _load_count
from host_load import EXIT_S

# A stand-in for the test session: starts one busy loop as its child, prints its pid, then waits
SESSION = f"""
import subprocess, sys, time
loop = subprocess.Popen([sys.executable, "-c", {BUSY_LOOP!r}, "0", str(__import__("os").getpid())],
                        stdout=subprocess.PIPE, text=True)
assert loop.stdout.readline().strip() == "busy"
print(loop.pid, flush=True)
time.sleep(600)
"""


def _alive(pid: int) -> bool:
    try:
        state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _cpu_ticks(pid: int) -> int:
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])  # utime + stime


def test_a_busy_loop_spins_and_stops_when_its_session_is_killed():
    session = subprocess.Popen([sys.executable, "-c", SESSION], stdout=subprocess.PIPE, text=True)
    loop = None
    try:
        loop = int(session.stdout.readline())
        ticks = _cpu_ticks(loop)
        time.sleep(0.5)
        assert _cpu_ticks(loop) > ticks  # it runs: it takes CPU time
        session.send_signal(signal.SIGKILL)  # no atexit, no pytest hook: the loop must notice
        session.wait(EXIT_S)
        deadline = time.monotonic() + EXIT_S
        while _alive(loop) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(loop), "the busy loop outlived its session"
    finally:
        if session.poll() is None:
            session.kill()
            session.wait(EXIT_S)
        if loop is not None and _alive(loop):
            os.kill(loop, signal.SIGKILL)


def test_the_load_count_is_checked():
    cpus = len(os.sched_getaffinity(0))
    assert _load_count("all") == cpus and _load_count("0") == 0 and _load_count("3") == 3
    for bad in ("x", "-1", str(4 * cpus + 1)):
        with pytest.raises(pytest.UsageError, match="--load-cpus"):
            _load_count(bad)


def test_the_watch_passes_skips_or_fails_by_the_hosts_stall():
    """HostWatch.judge: in time passes; late by no more than the host's stall skips; late by more,
    or never, on a host that did not stall that long, fails."""
    from host_load import HostWatch

    watch = HostWatch.__new__(HostWatch)  # its figures given, not measured
    watch._result = {"lateness_us": {"max": 50_000.0}}  # the host stalled a sleeper 50 ms
    watch.judge(90.0, 100.0, "in time")
    with pytest.raises(pytest.skip.Exception, match="the host stalled"):
        watch.judge(140.0, 100.0, "late by 40 ms")
    with pytest.raises(pytest.fail.Exception, match="not by the host's stall"):
        watch.judge(200.0, 100.0, "late by 100 ms")
    with pytest.raises(pytest.skip.Exception):
        watch.judge(200.0, 100.0, "late by 100 ms, the run stalled 150 ms", run_stall_ms=150.0)
    with pytest.raises(pytest.skip.Exception):
        watch.judge(None, 10.0, "never, within a stall longer than its limit")
    with pytest.raises(pytest.fail.Exception, match="did not happen"):
        watch.judge(None, 100.0, "never")


def test_the_watch_runs_the_host_checks_timer_probe():
    from host_load import HostWatch

    with HostWatch(0.3) as watch:
        result = watch.result()
    assert result["period_us"] == 1000.0 and result["wake_ups"] == 300
    assert watch.longest_stall_ms() == result["lateness_us"]["max"] / 1e3 >= 0.0
