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
