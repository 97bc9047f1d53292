"""The timing policy of the real-time bench: the stall line, the peers' silence timeout, the time
scale (simulated seconds per wall second) and the checks that keep them consistent, and the
torque's age at the plant.
"""

from __future__ import annotations

import numpy as np

STALL_MS = 10.0
"""A stall of the loop this long is enough to leave the bound: a constant delay of 10 ms already
makes the FPBSMC diverge (docs/latency.md). The bench's summary and ``hil host-check`` say when
there was one, so that tracking figures are not read as the controller's."""


def percentiles(samples: np.ndarray, keys=("p50", "p99", "p999", "max")) -> dict[str, float | None]:
    """Percentiles of a sample (same unit in, same unit out); ``None`` when there are no samples."""
    samples = np.asarray(samples, dtype=float)
    samples = samples[np.isfinite(samples)]
    if samples.size == 0:
        return dict.fromkeys(keys)
    table = {"p50": 50.0, "p90": 90.0, "p99": 99.0, "p999": 99.9}
    out: dict[str, float | None] = {}
    for key in keys:
        out[key] = float(samples.max()) if key == "max" else float(np.percentile(samples, table[key]))
    return out


PEER_TIMEOUT_MS = 100.0
"""How long a peer may stay silent (ms of wall time) before a process reacts, by default: the plant's
--watchdog-ms (its failsafe) and the controller's and the bridge's --peer-timeout-ms (an event)."""
MIN_TIMEOUT_STEPS = 5  # a silence timeout must span this many wall periods, or every stall fires it


READY_TIMEOUT_S = 120.0
"""How long ``hil run`` waits for every process to say READY before it gives up: a 9-DOF plant
compiling on a loaded host has taken 60 s."""
START_TIMEOUT_S = READY_TIMEOUT_S + 30.0
"""How long a peer waits for its first datagram before it gives up (``--start-timeout-s``): longer
than the launcher's READY wait, since a peer that is ready first waits for the slowest to start.
After the first datagram, ``--exit-after-s`` counts."""


MAX_TIME_SCALE = 20.0
"""The fastest time scale: at 1 kHz a step then lasts 50 us of wall time, about a UDP round trip
here. Faster, the loop cannot answer and only stale states arrive; lockstep runs as fast as the
loop can answer instead."""


def time_scale(text: str) -> float:
    """``--time-scale``: simulated seconds per wall-clock second in real time (argparse type;
    the option is :data:`hil.realtime.options.TIME_SCALE`)."""
    import argparse

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not np.isfinite(value) or value <= 0 or value > MAX_TIME_SCALE:
        raise argparse.ArgumentTypeError(
            f"{text!r}: the time scale must be a number > 0 and <= {MAX_TIME_SCALE:g} (1 = real time; "
            "faster than that, use --mode lockstep)"
        )
    return value


def check_time_scale(
    scale: float, step_s: float, timeouts_ms: dict[str, float], mode: str = "realtime", mavlink: bool = False
) -> None:
    """Refuse a time scale that cannot work; ``ValueError`` with the reason.

    A time scale paces real time: it is refused in lockstep, and with MAVLink servos, which move in
    wall time. At scale ``s`` a step of ``h`` lasts ``h / s`` of wall time; the watchdog and the
    peers' silence timeouts count wall time, so each (``timeouts_ms``: its option and value) must
    span :data:`MIN_TIMEOUT_STEPS` periods. The error then names the smallest scale that works.
    The launcher checks before anything starts, and each process checks its own.
    """
    if scale == 1.0:
        return
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"--time-scale {scale}: the time scale must be a positive number (1 = real time)")
    if mode != "realtime":
        raise ValueError(
            f"--time-scale {scale:g}: a time scale paces real time, not lockstep "
            "(lockstep runs as fast as the loop answers)"
        )
    if mavlink:
        raise ValueError(
            f"--time-scale {scale:g}: servos over MAVLink move in wall time; the scale must be 1"
        )
    period_ms = step_s / scale * 1e3
    name, shortest = min(timeouts_ms.items(), key=lambda item: item[1])
    if MIN_TIMEOUT_STEPS * period_ms > shortest:
        least = MIN_TIMEOUT_STEPS * step_s * 1e3 / shortest
        raise ValueError(
            f"--time-scale {scale:g}: a step of {step_s * 1e3:g} ms then lasts {period_ms:g} ms of wall "
            f"time, and {name} ({shortest:g} ms) must span at least {MIN_TIMEOUT_STEPS} steps: "
            f"use a time scale of at least {least:g}, or a longer {name}"
        )


def wall_period_ns(step_s: float, args, timeouts_ms: dict[str, float], mavlink: bool = False) -> int:
    """The wall-clock period of one step of ``step_s``: ``step_s / --time-scale`` (ns), after the
    process has checked the scale against its own timeouts (:func:`check_time_scale`)."""
    scale = getattr(args, "time_scale", 1.0)
    check_time_scale(scale, step_s, timeouts_ms, getattr(args, "mode", "realtime"), mavlink)
    return int(round(step_s / scale * 1e9))


def torque_age_ms(applied_step: np.ndarray, step_s: float) -> np.ndarray:
    """Per step, how old the applied torque was: this step minus the step it was computed for, in ms.

    NaN where no torque had arrived yet (``applied_step`` -1). In lockstep it is 0 on every step
    that got its own torque; in real time it is at least one step, and a stall anywhere in the loop
    (plant, controller, bridge, or the host) shows as a run of growing ages.
    """
    applied_step = np.asarray(applied_step, dtype=float)
    age = np.arange(len(applied_step)) - applied_step
    return np.where(applied_step >= 0, age * step_s * 1e3, np.nan)
