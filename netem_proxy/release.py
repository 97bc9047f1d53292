"""How the netem proxy waits for a datagram's release time: the release schedules it can use.

A schedule blocks until the next release time less ``spin_s``, or until a datagram arrives, and
the proxy then spins the remaining ``spin_s`` on the clock (reading what arrives meanwhile). The
kinds of wait:

- ``select``: ``select(2)`` with the timeout to the next release. The kernel adds its timer slack
  to the timeout (50 us by default for a normal task, ``prctl(PR_SET_TIMERSLACK)``); ``slack_ns``
  sets it for the proxy's thread.
- ``timerfd``: a ``timerfd_create(2)`` timer armed at the absolute release time, in the same
  ``select`` as the sockets. Its expiry carries no timer slack.
- ``spin_s = inf``: never block while a datagram waits (busy polling; a whole CPU).

``priority``: ``SCHED_FIFO`` at that priority (needs CAP_SYS_NICE), so that the proxy's wake-up
preempts the normal tasks on its CPU at once instead of waiting for the scheduler's turn.
``SO_TXTIME`` with the ETF qdisc (the kernel releases the datagram at its time) would need a
qdisc on the loopback device, which changes every process's traffic on the host, and a kernel
with ETF (this one has none, nor netem): out of reach (docs/latency.md).
"""

from __future__ import annotations

import ctypes
import math
import os
import select
import socket
import time
from dataclasses import dataclass

CLOCK_MONOTONIC = 1
TFD_CLOEXEC = 0o2000000
TFD_NONBLOCK = 0o4000
TFD_TIMER_ABSTIME = 1
PR_SET_TIMERSLACK = 29
IDLE_WAIT_S = 0.05  # nothing queued: wake up at least this often (for stop and a duration)


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(None, use_errno=True)


@dataclass(frozen=True)
class ReleaseSchedule:
    """One release schedule: the wait (``select`` or ``timerfd``), the spin before each release
    (s; ``inf``: busy polling), the timer slack (ns; ``None``: the kernel's default) and the
    real-time priority (``None``: a normal task)."""

    wait: str = "timerfd"
    spin_s: float = 50e-6
    slack_ns: int | None = None
    priority: int | None = 10

    @property
    def name(self) -> str:
        spin = "busy" if math.isinf(self.spin_s) else f"spin {self.spin_s * 1e6:g}us"
        parts = [self.wait, spin]
        if self.slack_ns is not None:
            parts.append(f"slack {self.slack_ns}ns")
        if self.priority is not None:
            parts.append(f"fifo {self.priority}")
        return ", ".join(parts)


def parse_schedule(text: str) -> ReleaseSchedule:
    """``WAIT[,spin=US|busy][,slack=NS][,fifo=PRIORITY]``, e.g. ``timerfd,spin=50,fifo=10``: what is
    not given is off (no spin, the kernel's slack, a normal task). Errors are one line."""
    words = [w.strip() for w in text.split(",")]
    if "" in words:
        raise ValueError(f"release schedule {text!r}: an empty item (two commas, or one at an end)")
    if not words or words[0] not in ("select", "timerfd"):
        raise ValueError(f"release schedule {text!r}: the first word must be select or timerfd")
    values: dict = {"wait": words[0], "spin_s": 0.0, "priority": None}
    given: dict[str, str] = {}
    for word in words[1:]:
        key, _, value = word.partition("=")
        setting = "spin" if key == "busy" else key  # busy and spin=US set the same thing
        if setting in given:  # the last would win without a word
            raise ValueError(f"release schedule {text!r}: {word!r} after {given[setting]!r}: give it once")
        given[setting] = word
        if key in ("spin", "slack", "fifo"):
            try:
                float(value)
            except ValueError:
                raise ValueError(f"release schedule {text!r}: {word!r}: {value!r} is not a number") from None
        try:
            if key == "busy" and not value:
                values["spin_s"] = math.inf
            elif key == "spin":
                spin = float(value)
                if not 0 <= spin <= 10_000:
                    raise ValueError
                values["spin_s"] = spin / 1e6
            elif key == "slack":
                values["slack_ns"] = int(value)
                if values["slack_ns"] < 1:
                    raise ValueError
            elif key == "fifo":
                values["priority"] = int(value)
                if not 1 <= values["priority"] <= 99:
                    raise ValueError
            else:
                raise KeyError
        except KeyError:
            raise ValueError(
                f"release schedule {text!r}: unknown {word!r} (spin=US, busy, slack=NS, fifo=1-99)"
            ) from None
        except ValueError:
            raise ValueError(
                f"release schedule {text!r}: {word!r} is out of range "
                "(spin 0-10000 us, slack >= 1 ns, fifo 1-99)"
            ) from None
    return ReleaseSchedule(**values)


class Waiter:
    """Blocks the proxy's thread per its :class:`ReleaseSchedule`; ``apply`` sets the thread's
    slack and priority (an ``OSError`` names what the kernel refused)."""

    def __init__(self, schedule: ReleaseSchedule, sockets: list[socket.socket]) -> None:
        self.schedule = schedule
        self.sockets = sockets
        self.timer_fd: int | None = None
        self.armed_at: float | None = None
        if schedule.wait == "timerfd":
            self.libc = _libc()
            fd = self.libc.timerfd_create(CLOCK_MONOTONIC, TFD_NONBLOCK | TFD_CLOEXEC)
            if fd < 0:
                raise OSError(ctypes.get_errno(), "timerfd_create failed")
            self.timer_fd = fd

    def apply(self) -> str | None:
        """Set the thread's timer slack and priority. ``None``, or why the kernel refused the
        priority (the proxy then runs as a normal task and its report says so)."""
        s = self.schedule
        if s.slack_ns is not None and _libc().prctl(PR_SET_TIMERSLACK, s.slack_ns, 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_SET_TIMERSLACK) refused")
        if s.priority is not None:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(s.priority))
            except OSError as exc:
                return f"SCHED_FIFO {s.priority} refused ({exc.strerror}; it needs CAP_SYS_NICE)"
        return None

    def _arm(self, at: float | None) -> None:
        """The timer set to fire at ``at`` (monotonic s), or disarmed; only when that changes."""
        if at == self.armed_at or self.timer_fd is None:
            return
        value = _Itimerspec()
        if at is not None:
            ns = max(1, int(at * 1e9))
            value.it_value.tv_sec, value.it_value.tv_nsec = divmod(ns, 1_000_000_000)
        if self.libc.timerfd_settime(self.timer_fd, TFD_TIMER_ABSTIME, ctypes.byref(value), None) != 0:
            raise OSError(ctypes.get_errno(), "timerfd_settime failed")
        self.armed_at = at

    def wait(self, wake: float | None, listen: bool = True) -> list[socket.socket]:
        """Block until ``wake`` (monotonic s; None: nothing to wake for) or, if ``listen``, until a
        socket is readable; the readable sockets (possibly none). The proxy's ``wake`` is the next
        release time less the schedule's spin."""
        sockets = self.sockets if listen else []
        now = time.monotonic()
        if wake is not None and wake <= now:
            readable, _, _ = select.select(sockets, [], [], 0.0)
            return readable
        if self.timer_fd is None:
            timeout = IDLE_WAIT_S if wake is None else min(IDLE_WAIT_S, wake - now)
            readable, _, _ = select.select(sockets, [], [], timeout)
            return readable
        self._arm(wake)
        readable, _, _ = select.select([*sockets, self.timer_fd], [], [], IDLE_WAIT_S)
        if self.timer_fd in readable:
            self.armed_at = None  # it fired; re-arming for the same time must not be skipped
            try:
                os.read(self.timer_fd, 8)
            except BlockingIOError:
                pass
            readable = [r for r in readable if r is not self.timer_fd]
        return readable

    def close(self) -> None:
        if self.timer_fd is not None:
            os.close(self.timer_fd)
            self.timer_fd = None
