"""The loop's health: the event kinds every bench process reports, what each says about the loop,
the verdict they add up to, and the exit codes of the processes and of ``hil run``.

One vocabulary for the whole bench. A process records an event with ``node.event(kind, ...)``
(:class:`hil.realtime.node.Node`); the kinds below are the ones the verdict reads. A kind in
:data:`FAILED` makes the run ``failed``; a kind in :data:`DEGRADED` makes it at least ``degraded``.
Any other kind (``reset``, ``plant_recovered``...) is informational.

The verdict of a run (:func:`verdict`) is

- ``failed``: the loop cannot be trusted: a non-finite or out-of-envelope state, a non-finite
  command, a peer locked out, a process that died, the loop held in failsafe longer than the
  failsafe limit, or a run that did no step;
- ``degraded``: the loop closed, but not at every step: a failsafe, a rejected torque or
  measurement, an observer reset, a host stall, a resynchronised peer, a log write that failed;
- ``healthy``: none of the above.

The verdict is about the loop, not the controller: whether the bound was kept is a separate figure
(``tracking.time_outside_bound_s``, which counts the time in failsafe as outside the bound).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

HEALTHY, DEGRADED_VERDICT, FAILED_VERDICT = "healthy", "degraded", "failed"
VERDICTS = (HEALTHY, DEGRADED_VERDICT, FAILED_VERDICT)

# Exit codes, of every bench process and of ``hil run`` (documented in docs/bench.md).
EXIT_OK = 0  # the run ended and its verdict is healthy or degraded
EXIT_CRASH = 1  # an unexpected exception (the traceback is in the process's log)
EXIT_USAGE = 2  # a bad configuration or command line, found before anything started
EXIT_LOOP_FAILED = 3  # the run ended, and its verdict is failed
EXIT_PEER_DIED = 4  # a bench process died or was killed (``hil run``: the one named first)

EXIT_MEANINGS = {
    EXIT_OK: "the run ended; its verdict is healthy or degraded",
    EXIT_CRASH: "a process raised an unexpected exception (see its log)",
    EXIT_USAGE: "a bad configuration or command line, found before anything started",
    EXIT_LOOP_FAILED: "the run ended, and its verdict is failed",
    EXIT_PEER_DIED: "a bench process died or was killed",
}

FAILSAFE_LIMIT_MS = 500.0
"""How long (ms of simulated time) the loop may be held in failsafe at a stretch before the run is
``failed``, by default (the plant's ``--failsafe-limit-ms``; its report's ``failsafe_limit_ms``)."""

FAILED: dict[str, str] = {
    "state_nonfinite": "the plant's state went non-finite",
    "state_out_of_envelope": "the plant's state left its physical envelope",
    "command_nonfinite": "the control law returned a non-finite torque",
    "law_error": "the control law raised an exception",
    "peer_locked_out": "a peer's datagrams were refused for longer than the peer timeout",
    "failsafe_limit": "the loop was held in failsafe for longer than the failsafe limit",
    "process_died": "a bench process died",
    "overrun_limit": "the plant overran its deadline --max-overruns times (--overrun-policy stop)",
    "peer_lost": "a peer stayed silent until the process gave up on it (--peer-dead-s, --exit-after-s)",
}
"""Event kinds that make a run ``failed``, with the reason the verdict gives."""

DEGRADED: dict[str, str] = {
    "watchdog": "the plant's watchdog applied the failsafe",
    "missed_frame": "a lockstep step had no delivered torque (failsafe for that step)",
    "torque_rejected": "the plant refused a delivered torque (non-finite or beyond the actuator's limit)",
    "measurement_rejected": "the controller refused an implausible measurement",
    "observer_reset": "the disturbance observer was reset (its state would have gone non-finite)",
    "servos_neutral": "the servo bridge put the servos to neutral (controller silent)",
    "vehicle_link_lost": "the servo bridge lost its vehicle (failsafe)",
    "peer_resynchronised": "a receiver re-synchronised its sequence window to a peer",
    "log_write_failed": "a log could not be written (the loop went on)",
    "command_clipped": "the servo bridge clipped commands beyond its limit (cap or --torque-limit-Nm)",
    "recording_incomplete": "the MCAP lacks datagrams that their senders sent (the recorder lost copies)",
    "law_overrun": "the control law took longer than its step budget",
    "host_stall": "the host stalled the loop",
}
"""Event kinds that make a run at least ``degraded``, with the reason the verdict gives."""


def classify(kind: str) -> str:
    """``failed``, ``degraded`` or ``healthy`` for one event kind."""
    if kind in FAILED:
        return FAILED_VERDICT
    if kind in DEGRADED:
        return DEGRADED_VERDICT
    return HEALTHY


def verdict(
    events: Iterable[Mapping[str, Any]], extra: Iterable[tuple[str, str]] = ()
) -> tuple[str, list[str]]:
    """The verdict of a run and its reasons (one line each, most severe first).

    ``events`` are the processes' event records (``kind`` and optionally ``process``); ``extra`` are
    findings that are not events, as ``(verdict, reason)`` pairs (a process that exited non-zero, no
    step at all, a host stall found from the timing logs...). Each kind is reported once, with its
    count and the processes that reported it.
    """
    counts: dict[str, int] = {}
    where: dict[str, set[str]] = {}
    for event in events:
        kind = str(event.get("kind"))
        if classify(kind) == HEALTHY:
            continue
        counts[kind] = counts.get(kind, 0) + 1
        where.setdefault(kind, set()).add(str(event.get("process", "?")))
    reasons: list[tuple[int, str]] = []
    for kind, n in counts.items():
        text = FAILED.get(kind) or DEGRADED[kind]
        rank = VERDICTS.index(classify(kind))
        reasons.append((rank, f"{kind}: {text} ({n}x, {', '.join(sorted(where[kind]))})"))
    for level, reason in extra:
        reasons.append((VERDICTS.index(level), reason))
    if not reasons:
        return HEALTHY, []
    reasons.sort(key=lambda item: -item[0])
    return VERDICTS[reasons[0][0]], [text for _, text in reasons]


def exit_code(run_verdict: str, died: bool = False) -> int:
    """The exit code of a run that ended, from its verdict (a process that died is decided by the
    launcher: ``died`` gives :data:`EXIT_PEER_DIED`)."""
    if died:
        return EXIT_PEER_DIED
    return EXIT_LOOP_FAILED if run_verdict == FAILED_VERDICT else EXIT_OK


def describe_exit(code: int | None) -> str:
    """``exit 3, the loop failed`` / ``exit -9, killed by SIGKILL``: a process's exit status in words."""
    if code is None:
        return "still running"
    if code < 0:
        import signal

        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"exit {code}, killed by {name}"
    meaning = EXIT_MEANINGS.get(code)
    return f"exit {code}" + (f", {meaning}" if meaning and code != EXIT_OK else "")
