"""Timing in tests on a shared host: the bounds for waiting on processes, and the runs that a stall
of the host decides.

- A test that waits for a process to start, answer or exit waits with one of the bounds below.
  They are generous on purpose: on a loaded 2-CPU host a bench process takes tens of seconds to
  start (imports, the compiled kernels). A slow host makes such a test slower, never failed.
- A real-time figure that a stall of the host can spoil (the bound, a detection time, a run cut
  short because the plant ran open loop through a catch-up burst) is judged on the first of
  ``ATTEMPTS`` runs that did not stall, by the run's own measure of the host (the summary's
  ``longest_stall_ms``, the worst of the plant's three clocks, and its ``host_stall`` verdict
  reason). Every attempt still checks the invariants that hold under any load. If every attempt
  stalled, the test skips and gives the figures.
"""

from __future__ import annotations

from hil.bench.options import BenchOptions
from hil.realtime.timing import STALL_MS

READY_S = BenchOptions().ready_timeout_s
"""A process prints READY within this (the launcher's own bound for its processes)."""
EXIT_S = 60.0
"""A process told to stop, or left without its peers, has exited within this."""
ATTEMPTS = 3
"""Runs a stall-sensitive test makes before it calls the host unfit and skips."""


def stalled(summary: dict) -> bool:
    """Did the host stall this real-time run for ``STALL_MS`` or more (simulated time)?"""
    stall = summary.get("longest_stall_ms")
    return stall is not None and stall >= STALL_MS


def stall_named(summary: dict) -> bool:
    """The run's verdict names the host's stall (its ``host_stall`` reason)."""
    return any(reason.startswith("host_stall") for reason in summary.get("verdict_reasons", []))


class HostWatch:
    """The host check's timer probe (``hil host-check``, host_check/check.py) running beside a
    test for ``seconds``: how late this host woke a process that sleeps to a 1 ms schedule over
    the window the test times. A process that answers in time on a quiet host answers late by
    about that much on a stalled one, so a time the test measures is judged against it."""

    def __init__(self, seconds: float) -> None:
        import subprocess
        import sys

        self.seconds = seconds
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "host_check.check", "--probe", "timer", "--seconds", str(seconds)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        line = self.proc.stderr.readline() if self.proc.stderr else ""  # its loop starts now
        assert line.startswith("probing"), line
        self._result: dict | None = None

    def result(self) -> dict:
        """The probe's figures (waits for the end of its window)."""
        if self._result is None:
            import json

            out, err = self.proc.communicate(timeout=self.seconds + EXIT_S)
            assert self.proc.returncode == 0, err
            self._result = json.loads(out)
        return self._result

    def longest_stall_ms(self) -> float:
        """The latest wake-up of the window (ms)."""
        return (self.result()["lateness_us"]["max"] or 0.0) / 1e3

    def judge(self, measured_ms: float | None, limit_ms: float, what: str, run_stall_ms: float = 0.0) -> None:
        """``measured_ms`` within ``limit_ms`` passes. Over it by no more than the host's longest
        stall of the window, it is not decidable on this host now: skip, with the figures. Over
        it by more, it fails: the code was late, not the host. ``None``: it never happened
        before the run ended (late by the whole rest of the run). ``run_stall_ms``: a bench run's
        own measure of the same window (its summary's ``longest_stall_ms``), which sees a process
        starved of CPU time where the sleeping probe is woken in time."""
        import pytest

        if measured_ms is not None and measured_ms <= limit_ms:
            return
        stall = max(self.longest_stall_ms(), run_stall_ms or 0.0)
        if measured_ms is None:
            if stall > limit_ms:
                pytest.skip(f"the host stalled ({stall:.0f} ms): {what} did not happen before the run ended")
            pytest.fail(f"{what} did not happen, and the host's longest stall was {stall:.0f} ms")
        figures = (
            f"{what}: {measured_ms:.0f} ms against {limit_ms:.0f} ms; the host's longest stall {stall:.0f} ms"
        )
        if measured_ms <= limit_ms + stall:
            pytest.skip(f"the host stalled: {figures}")
        pytest.fail(f"late, and not by the host's stall: {figures}")

    def close(self) -> None:
        if self._result is None:  # not read: stop it, and reap it
            self.proc.kill()
            self.proc.communicate()

    def __enter__(self) -> HostWatch:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
