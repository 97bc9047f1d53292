"""The UDP endpoint of the bench processes and its wall-clock wait strategies.

**Absolute schedule.** Step ``k`` is due at ``t0 + k h`` on the monotonic clock. Waiting never
accumulates drift, because each deadline is computed from ``t0``, never from the previous wake-up.
Three wait strategies (ANCHORS "Real-time plant and controller over UDP"; measured here by the
``timers`` case of ``bench/bench_realtime.py``):

- ``sleep``: ``select`` with a timeout to the deadline (the kernel's timer slack decides);
- ``spin`` (default, measured best here): busy-poll the socket until the deadline (one core);
- ``hybrid``: ``select`` until ``spin_margin`` before the deadline, then busy-poll.

While waiting, the socket is watched: datagrams are handled the moment they arrive. That lets
the plant timestamp a delivered torque precisely (loop latency) without a second thread.

**Bounded cost under any traffic.** Every read is bounded: ``receive_all`` reads at most
:data:`RECEIVE_BUDGET` datagrams, and never past the step's deadline (``until_ns``), so a flood
costs a bounded time per step and never takes a deadline; what it leaves waits in the kernel's
socket buffer (2 MB; beyond that the kernel drops the excess). Before anything is decoded, a
source that is not one of the receiver's peers (a source whose datagrams it used) spends a token
of its own bucket (20,000/s) and one of the bucket all non-peers share (:data:`STRANGER_PPS`);
without one, the datagram is counted (``rate_limited``) and dropped at the cost of a read. So a
flood from one port or from many costs bounded decoding time, and the peers' datagrams are never
rate-limited. The table of buckets holds at most :data:`RATE_TABLE_SIZE` sources (the least
recently seen is forgotten), so a million source ports cost no memory.
"""

from __future__ import annotations

import os
import select
import socket
import struct
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from hil.io.copies import CopyBatch
from hil.io.protocol import LOCKOUT_NS, Address, LinkStats, MessageType, encode

if TYPE_CHECKING:
    import argparse

STRATEGIES = ("hybrid", "sleep", "spin")
_CONTROL = MessageType.CONTROL
# SO_TIMESTAMPNS (Linux socket(7)): the kernel stamps each datagram, CLOCK_REALTIME, when it reaches
# the socket's queue; the stamp comes with recvmsg as an SCM_TIMESTAMPNS control message
MSG_TRUNC = socket.MSG_TRUNC
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
TIMESPEC = struct.Struct("@qq")  # struct timespec of a 64-bit Linux: seconds, nanoseconds
CONTROL_SPACE = socket.CMSG_SPACE(TIMESPEC.size)
_TIMESPEC_SIZE, _SOL_SOCKET = TIMESPEC.size, socket.SOL_SOCKET
SPIN_S = 50e-6
"""``--poll spin``: how long a receive polls before it sleeps in ``select`` (the ring of three
processes in bench/bench_loop.py measures the hand-off this saves and the CPU it steals)."""
RECEIVE_BUDGET = 64  # datagrams one receive_all reads at most (about 0.1-0.5 ms of decoding)
FINAL_BUDGET = 4  # ... the last look at the socket once a deadline has come
RATE_TABLE_SIZE = 1024  # sources whose token buckets are kept
BURST = 2000.0  # tokens of a source's bucket
# All sources that are not peers together: 20,000 datagrams/s decoded at most (with a burst of
# 2,000), so a flood from many ports costs about 0.1-0.4 s of decoding per second at worst, and the
# rest is read and counted (rate_limited) at the cost of a read
STRANGER_PPS, STRANGER_BURST = 20000.0, 2000.0


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` -> ``(host, port)``; a clear error otherwise."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"address {text!r} is not HOST:PORT")
    return host, int(port)


class PeriodicArrival:
    """Predicts when the next datagram of a periodic sender arrives, from its step numbers.

    The phase ``arrival - step h`` is tracked by its minimum (the arrivals that were not delayed
    by this process's own wake-up); a jump of more than ``reset_ns`` (the sender paused or
    restarted) starts it afresh. ``expected(step)`` is the earliest arrival of that step.
    """

    def __init__(self, period_ns: int, reset_ns: int = 5_000_000) -> None:
        self.period_ns, self.reset_ns = period_ns, reset_ns
        self.phase: int | None = None
        self.last_step = -1

    def observe(self, step: int, arrival_ns: int) -> None:
        phase = arrival_ns - step * self.period_ns
        if self.phase is None or phase < self.phase or phase - self.phase > self.reset_ns:
            self.phase = phase
        self.last_step = step

    def expected(self) -> int | None:
        if self.phase is None:
            return None
        return self.phase + (self.last_step + 1) * self.period_ns


class Endpoint:
    """One bound UDP socket with its receive counters and a sequence number per destination."""

    def __init__(
        self,
        bind: tuple[str, int],
        name: str,
        warn: Callable[[str], object] = print,
        busy_poll: bool = False,
        key: bytes | None = None,
        spin_s: float = 0.0,
        rate_limit_pps: float = 20000.0,
    ) -> None:
        self.name = name
        self.key = key
        # Per-source token bucket: a flood from one address is dropped before it is decoded, so it
        # cannot starve the loop. 20,000/s with a burst of 2,000 is 20 times a 1 kHz peer's rate.
        self.rate_limit_pps = rate_limit_pps
        # source: (tokens, time), least recently seen first; at most RATE_TABLE_SIZE
        self._buckets: OrderedDict[tuple[str, int], tuple[float, float]] = OrderedDict()
        self.rate_limited = 0
        self.truncated = 0  # datagrams longer than a read (4096 bytes): dropped unseen, counted
        self.control_from: frozenset[Address] | None = None  # who may send CONTROL (LinkStats)
        self.lockout_ns = LOCKOUT_NS  # the peer timeout: refused this long is a lock-out (LinkStats)
        # sources whose datagrams were used (LinkStats.use): never rate-limited; at most 8 (MAX_CANDIDATES)
        self.peers: set[Address] = set()
        self._strangers = (STRANGER_BURST, time.monotonic())  # the shared bucket of the others
        # busy_poll: wait for datagrams by polling with sched_yield instead of sleeping in select.
        # Costs a core while waiting, saves the wake-up of a halted vCPU (lockstep speed).
        self.busy_poll = busy_poll
        # spin_s (``--poll spin``): poll without yielding for at most this long, then sleep in select
        self.spin_s = spin_s
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.sock.bind(bind)
        self.sock.setblocking(False)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            self.kernel_stamps = True
        except OSError:  # not Linux: the read time stands for the arrival
            self.kernel_stamps = False
        # the datagram being handled (see receive_all), and the last one sent (see send): ns of
        # CLOCK_REALTIME, the clock of the header's send_time_ns, so that hops can be subtracted
        self.arrival_ns = 0  # the kernel's stamp: the datagram reached this socket's queue
        self.read_ns = 0  # this process read it (recvmsg returned)
        self.send_ns = 0  # the send_time_ns in the header of the last datagram sent
        self.address = self.sock.getsockname()
        if self.address[0] not in ("127.0.0.1", "localhost") and key is None:
            warn(f"{name}: bound to {self.address[0]}, not loopback, without a key: anyone on that network "
                 "can send it datagrams (use --key-file)")  # fmt: skip
        self.stats: dict[str, LinkStats] = {}
        self.sent: dict[str, int] = {}
        self.copy_to: tuple[str, int] | None = None  # the recorder: gets a copy of every datagram
        self.copies = CopyBatch(self._send_copy)  # the copies not yet sent to the recorder (see copy)
        self._seq: dict[str, int] = {}
        self.on_peer: Callable[[str, dict], None] | None = None  # first contact of a source (LinkStats)

    def link(self, name: str) -> LinkStats:
        if name not in self.stats:
            self.stats[name] = LinkStats(
                name,
                key=self.key,
                on_peer=self.on_peer,
                control_from=self.control_from,
                lockout_ns=self.lockout_ns,
                trusted=self.peers,
            )
        return self.stats[name]

    def allow(self, source: tuple[str, int]) -> bool:
        """Charge ``source`` for one more datagram, as a read is charged (:meth:`_allowed`), without
        counting a refusal here: the recorder charges each datagram of a batch after the first and
        counts what it leaves unread itself, so a batch costs a stranger as many tokens as its
        datagrams would alone."""
        return self._charge(source)

    def _allowed(self, source: tuple[str, int]) -> bool:
        """The cheap gate before decoding: a peer (a source whose datagrams were used) always
        passes; any other source spends a token of its own bucket and one of the bucket all such
        sources share, so a flood from many ports is also read and counted cheaply."""
        if self._charge(source):
            return True
        self.rate_limited += 1
        return False

    def _charge(self, source: tuple[str, int]) -> bool:
        """Spend a token of ``source``'s bucket and of the strangers' shared one (a peer: none)."""
        if source in self.peers:
            return True
        now = time.monotonic()
        tokens, last = self._strangers
        tokens = min(STRANGER_BURST, tokens + (now - last) * STRANGER_PPS)
        if tokens < 1.0:
            self._strangers = (tokens, now)
            return False
        self._strangers = (tokens - 1.0, now)
        buckets = self._buckets
        entry = buckets.pop(source, None)
        if entry is None:
            tokens = BURST
            if len(buckets) >= RATE_TABLE_SIZE:
                buckets.popitem(last=False)  # the least recently seen source
        else:
            tokens = min(BURST, entry[0] + (now - entry[1]) * self.rate_limit_pps)
        if tokens < 1.0:
            buckets[source] = (tokens, now)
            return False
        buckets[source] = (tokens - 1.0, now)
        return True

    def send(
        self,
        link: str,
        address: tuple[str, int],
        kind: MessageType,
        step: int,
        sim_time_ns: int,
        **payload: Any,
    ) -> int:
        seqs = self._seq
        seq = seqs.get(link, 0)
        seqs[link] = seq + 1
        self.send_ns = sent = time.time_ns()
        data = encode(kind, seq, step, sim_time_ns, key=self.key, send_time_ns=sent, **payload)
        try:
            self.sock.sendto(data, address)
            sent_on = self.sent
            sent_on[link] = sent_on.get(link, 0) + 1
        except OSError:
            pass  # a full buffer or an unreachable peer must not stop the loop
        if self.copy_to is not None and kind != _CONTROL:
            self.copy(data)
        return seq

    def copy(self, data: bytes) -> None:
        """Queue ``data`` for the recorder, in a batch (:class:`hil.io.copies.CopyBatch`) that goes
        out as one datagram when the next copy would not fit, when its oldest copy is
        :data:`hil.io.copies.BATCH_AGE_NS` old, or at :meth:`flush` (:meth:`close` calls it). Never
        blocks, never raises: a batch the socket cannot take is dropped, and the recorder's counts
        against each link's ``sent`` show the loss."""
        assert self.copy_to is not None, "copy() is called only with a recorder (copy_to) set"
        self.copies.add(data, time.monotonic_ns())

    def flush(self) -> None:
        """Send the recorder the copies waiting in the batch, if any."""
        self.copies.flush()

    def _send_copy(self, data: bytes | bytearray) -> None:
        """One datagram to the recorder (a batch, or a copy too large for one); never raises."""
        if self.copy_to is None:
            return
        try:
            self.sock.sendto(data, self.copy_to)
        except OSError:
            pass

    def telemetry(self, kind: MessageType, step: int, sim_time_ns: int, values: np.ndarray) -> None:
        if self.copy_to is not None:
            seq = self._seq.get("telemetry", 0)
            self._seq["telemetry"] = seq + 1
            self.copy(encode(kind, seq, step, sim_time_ns, values=values, key=self.key))

    def receive_all(
        self,
        handle: Callable[[bytes, tuple], None],
        until_ns: int | None = None,
        budget: int = RECEIVE_BUDGET,
    ) -> int:
        """Hand pending datagrams to ``handle``: at most ``budget`` of them (and 8 times that read),
        none once the monotonic clock has passed ``until_ns``; return how many were read. The rest
        wait in the socket for the next call.

        While ``handle`` runs, :attr:`arrival_ns` is the kernel's stamp of the datagram it is given
        (``SO_TIMESTAMPNS``: it reached this socket's queue) and :attr:`read_ns` the moment this
        process read it, both CLOCK_REALTIME as the header's ``send_time_ns``: the sender's send
        to the arrival is the hop's transit, the arrival to the read this process's wake-up."""
        count = reads = 0
        clock, wall = time.monotonic_ns, time.time_ns
        recvmsg, unpack = self.sock.recvmsg, TIMESPEC.unpack_from
        peers, allowed = self.peers, self._allowed  # a peer passes at once (see _allowed)
        while count < budget and reads < 8 * budget:  # a rate-limited read costs about a tenth
            if until_ns is not None and reads and clock() >= until_ns:
                break
            try:
                data, ancillary, msg_flags, source = recvmsg(4096, CONTROL_SPACE)
            except (BlockingIOError, InterruptedError):
                return reads
            except OSError:
                return reads  # e.g. ICMP port unreachable surfaced on Linux
            read = wall()
            reads += 1
            if msg_flags & MSG_TRUNC:  # longer than any datagram of the protocol: never seen whole
                self.truncated += 1
                continue
            if source in peers or allowed(source):
                count += 1
                arrival = read
                for level, kind, stamp in ancillary:
                    if level == _SOL_SOCKET and kind == SO_TIMESTAMPNS and len(stamp) >= _TIMESPEC_SIZE:
                        seconds, nanoseconds = unpack(stamp)
                        arrival = seconds * 1_000_000_000 + nanoseconds
                self.arrival_ns, self.read_ns = arrival, read
                handle(data, source)
        return reads

    def wait_readable(self, timeout_s: float) -> bool:
        """Whether a datagram is readable within ``timeout_s``: sleeping in ``select`` (``block``),
        polling with ``sched_yield`` (``busy``), or polling for at most ``spin_s`` and then sleeping
        (``spin``)."""
        if timeout_s <= 0:
            return False
        sock = [self.sock]
        if self.busy_poll:
            end = time.monotonic() + timeout_s
            while True:
                readable, _, _ = select.select(sock, [], [], 0)
                if readable:
                    return True
                if time.monotonic() > end:
                    return False
                os.sched_yield()
        if self.spin_s > 0:
            start = time.monotonic()
            spin_end = start + min(self.spin_s, timeout_s)
            while True:
                readable, _, _ = select.select(sock, [], [], 0)
                if readable:
                    return True
                now = time.monotonic()
                if now > spin_end:
                    break
            timeout_s -= now - start
            if timeout_s <= 0:
                return False
        readable, _, _ = select.select(sock, [], [], timeout_s)
        return bool(readable)

    def wait_expected(self, expected_ns: int, margin_ns: int, timeout_s: float) -> bool:
        """Wait for a datagram expected at ``expected_ns`` (monotonic): sleep in ``select`` until
        ``margin_ns`` before it, then busy-poll (with ``sched_yield``) until one arrives or the
        expected time is a margin past, then sleep again up to ``timeout_s``.

        A periodic peer's datagram then finds this process awake, without the wake-up of a halted
        vCPU, at the cost of about ``2 margin / period`` of a core."""
        now = time.monotonic_ns()
        early = expected_ns - margin_ns - now
        if early > 0 and self._select(early / 1e9):
            return True
        end = expected_ns + margin_ns
        sock = [self.sock]
        while time.monotonic_ns() < end:
            readable, _, _ = select.select(sock, [], [], 0)
            if readable:
                return True
            os.sched_yield()
        return self._select(timeout_s)

    def _select(self, timeout_s: float) -> bool:
        readable, _, _ = select.select([self.sock], [], [], timeout_s)
        return bool(readable)

    def wait_until(
        self, deadline_ns: int, handle: Callable[[bytes, tuple], None], strategy: str, spin_margin_ns: int
    ) -> None:
        """Wait for ``deadline_ns`` (monotonic) while handling datagrams as they arrive; a flood
        delays the deadline by at most one datagram's handling and :data:`FINAL_BUDGET` more."""
        clock = time.monotonic_ns
        if strategy != "spin":
            margin = 0 if strategy == "sleep" else spin_margin_ns
            while True:
                remaining = deadline_ns - margin - clock()
                if remaining <= 0:
                    break
                if self.wait_readable(remaining / 1e9):
                    self.receive_all(handle, deadline_ns - margin)
        while clock() < deadline_ns:
            self.receive_all(handle, deadline_ns)
        self.receive_all(handle, budget=FINAL_BUDGET)

    def close(self) -> None:
        """Send the copies still waiting for the recorder (:meth:`flush`), then close the socket."""
        self.flush()
        self.sock.close()


class PeriodicReceiver:
    """Mixin of the controller and the bridge: wait for the next datagram of a periodic sender.

    Needs ``self.endpoint``, ``self.arrivals`` (:class:`PeriodicArrival`) and ``self.args``
    (``--poll``, ``--spin-margin-us``).
    """

    endpoint: Endpoint
    arrivals: PeriodicArrival
    args: argparse.Namespace

    def waiter(self, deadline: float | None = None) -> bool:
        """Wait for the next datagram (see ``--poll``); True when one is readable. Never past
        ``deadline`` (monotonic s), the moment the peer would count as silent: its silence is
        then noticed at the timeout itself, not up to one 20 ms wait later."""
        limit = 0.02
        if deadline is not None:
            limit = min(limit, max(0.0, deadline - time.monotonic()) + 1e-4)
        expected = self.arrivals.expected()
        if self.args.poll == "expect" and expected is not None:
            margin = int(self.args.spin_margin_us * 1000)
            return self.endpoint.wait_expected(expected, margin, limit)
        return self.endpoint.wait_readable(limit)
