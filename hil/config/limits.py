"""The largest inputs the bench accepts, each in one place (docs/integrity.md lists them).

A value above one of these is refused with a one-line error before anything is allocated or
started: these are the sizes beyond which a run would exhaust memory or time, not physical limits.
"""

from __future__ import annotations

MAX_DURATION_S = 3600.0
"""The longest run (s): an hour, whether from a scenario file, a campaign or ``--duration``."""

MAX_STEPS = 3_600_000
"""The most steps of one run: an hour at 1 kHz. Each step keeps about 200 bytes of logs in the
plant and the simulator (about 0.7 GB at this maximum), so ``duration_s / step_s`` is bounded
as well as the duration."""

MAX_RATE_HZ = 100_000.0
"""The highest ``--rate`` (Hz): a step of 10 us, below which no process here keeps its deadline."""

MAX_RUNS = 100_000
"""The most runs of one campaign (the product of its sweeps' axes), counted before any run is built."""

MAX_EXTENDS_DEPTH = 16
"""The longest ``extends`` chain of a data file (the shipped files use two levels)."""

MAX_FILE_BYTES = 4_000_000
"""The largest data file (bytes); the shipped ones are a few kB."""

MAX_TORQUE_NM = 1e8
"""The largest torque a scenario may name (a disturbance's standard deviation, a bias): the bridge's
cap on any command (``--torque-limit-Nm``), 120 times the heavy canopy's q S b. A larger one is no
disturbance the bench could meet, and its square overflows the noise model's arithmetic."""
