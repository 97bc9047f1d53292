"""The CPU latency request (hil.realtime.cpu_latency): held for a run and dropped after it, reported
honestly when it cannot be held, and the same in `hil host-check` and `hil run`."""

from __future__ import annotations

import os
import struct
from pathlib import Path

import pytest

from hil.realtime.cpu_latency import DEVICE, CpuLatency, describe

WRITABLE = DEVICE.exists() and os.access(DEVICE, os.W_OK)


def _fds_on(path: Path) -> int:
    """How many of this process's descriptors are open on ``path``."""
    count = 0
    for fd in os.listdir("/proc/self/fd"):
        try:
            if os.readlink(f"/proc/self/fd/{fd}") == str(path):
                count += 1
        except OSError:
            pass
    return count


def _current_request_us() -> int:
    """The machine's current CPU latency target (reading the device gives the aggregate of every
    request held: 0 while ours is; the kernel's default, 2000 s, when none is)."""
    with open(DEVICE, "rb") as f:
        return struct.unpack("=i", f.read(4))[0]


@pytest.mark.skipif(not WRITABLE, reason=f"{DEVICE} is not writable here (needs root)")
def test_the_request_is_held_for_the_block_and_dropped_after_it():
    before = _fds_on(DEVICE)
    with CpuLatency("hold") as status:
        assert status["held"] is True and status["latency_us"] == 0 and "reason" not in status
        assert _fds_on(DEVICE) == before + 1
        assert _current_request_us() == 0  # the kernel took it: every CPU may only poll when idle
    assert _fds_on(DEVICE) == before  # closed: the request is gone with the block


@pytest.mark.skipif(not WRITABLE, reason=f"{DEVICE} is not writable here (needs root)")
def test_the_request_is_dropped_when_the_block_raises():
    before = _fds_on(DEVICE)
    with pytest.raises(RuntimeError), CpuLatency("hold"):
        assert _fds_on(DEVICE) == before + 1
        raise RuntimeError("the run failed")
    assert _fds_on(DEVICE) == before


def test_off_holds_nothing():
    before = _fds_on(DEVICE)
    with CpuLatency("off") as status:
        assert status["held"] is False and status["mode"] == "off" and "reason" not in status
        assert _fds_on(DEVICE) == before
    assert "not held (--cpu-latency off" in describe(status)


def test_a_device_that_cannot_be_opened_is_reported_with_its_reason_and_the_run_goes_on(tmp_path):
    missing = tmp_path / "no-such-device"
    with CpuLatency("hold", device=missing) as status:
        assert status["held"] is False
        assert status["reason"].startswith(str(missing)) and "No such file" in status["reason"]
    line = describe(status)
    assert "NOT held" in line and str(missing) in line
    # a device that takes no write (a directory cannot be opened for writing)
    with CpuLatency("hold", device=tmp_path) as status:
        assert status["held"] is False and str(tmp_path) in status["reason"]


def test_a_file_that_is_not_the_device_takes_the_write_but_is_not_called_held(tmp_path):
    """/dev/null or a plain file would take the 4 bytes and hold nothing: only the kernel's misc
    device is taken (and its read-back must say 0)."""
    for impostor in (Path("/dev/null"), tmp_path / "plain"):
        impostor.touch(exist_ok=True)
        with CpuLatency("hold", device=impostor) as status:
            assert status["held"] is False and "not the kernel's PM QoS device" in status["reason"], impostor


def test_an_unknown_mode_is_refused():
    with pytest.raises(ValueError, match="one of hold, off"):
        CpuLatency("sometimes")


def test_the_host_check_reports_the_request_it_measured_under():
    from host_check.check import host_check

    held = host_check(0.2)
    assert held["cpu_latency"]["mode"] == "hold" and held["cpu_latency"]["held"] is WRITABLE
    off = host_check(0.2, cpu_latency="off")
    assert off["cpu_latency"] == {
        "mode": "off",
        "held": False,
        "idle_driver": off["cpu_latency"]["idle_driver"],
    }


@pytest.mark.skipif(not WRITABLE, reason=f"{DEVICE} is not writable here (needs root)")
def test_a_run_holds_the_request_while_its_processes_run_and_reports_it(tmp_path):
    """A lockstep run: the summary says the request was held; once run_bench returns, the launcher
    holds nothing (the request is dropped with the run)."""
    from hil.bench.launcher import run_bench
    from hil.bench.options import BenchOptions

    before = _fds_on(DEVICE)
    summary = run_bench(
        BenchOptions(mode="lockstep", duration=0.2, rerun="off", out=str(tmp_path / "run"), record=False),
        log=lambda *_: None,
    )
    assert summary["verdict"] in ("healthy", "degraded")  # a loaded host may stall it: not the point here
    assert summary["cpu_latency"]["held"] is True and summary["cpu_latency"]["latency_us"] == 0
    assert _fds_on(DEVICE) == before
    off = run_bench(
        BenchOptions(
            mode="lockstep",
            duration=0.2,
            rerun="off",
            out=str(tmp_path / "off"),
            record=False,
            cpu_latency="off",
        ),
        log=lambda *_: None,
    )
    assert off["cpu_latency"]["held"] is False and off["cpu_latency"]["mode"] == "off"
