"""``hil netem``: a UDP proxy on loopback with one :class:`hil.core.netem.Impairment` per direction.

Each datagram gets a release time (its arrival plus the impairment's delay); a heap holds them in
order. The proxy waits for the next release time with a :class:`netem_proxy.release.ReleaseSchedule`
(by default a timerfd armed 50 us before it, then a spin, as a SCHED_FIFO task), sends the
datagram, and records its **release error**: the monotonic clock read just after ``sendto``
returned (on loopback the datagram is then in the receiver's socket queue) minus the release
time. The spec's vocabulary and semantics are tc-netem(8)'s, as :mod:`hil.core.netem` documents
them.

A flood cannot starve the releases, nor take a CPU: the proxy reads at most ``READ_BUDGET``
datagrams from a socket before it looks at its heap again, and at most ``READ_RATE`` datagrams a
second (a bucket of ``READ_BURST``); what it does not read waits in the kernel's socket buffer,
which drops the excess (``kernel_drops`` in the report). Each direction queues at most its
spec's ``limit`` datagrams (the rest are its ``limit_drops``).
"""

from __future__ import annotations

import heapq
import json
import math
import signal
import socket
import sys
import time
from array import array
from pathlib import Path

import numpy as np

from hil.core.netem import Impairment, NetemSpec, parse
from hil.realtime.timing import percentiles
from netem_proxy.release import ReleaseSchedule, Waiter, parse_schedule

READ_BUDGET = 16
"""Datagrams read from one socket before the proxy looks at its release heap again (about 3 us
each: a pass costs at most about 50 us of a release's time)."""
READ_RATE = 20_000.0
"""Datagrams a second the proxy reads at most, both sockets together: 20 times a 1 kHz link's two
directions' worth, and at a few us each, a small part of a CPU even at SCHED_FIFO."""
READ_BURST = 2_000.0
"""The bucket of :data:`READ_RATE`: a burst the proxy reads at once."""
RECORDS = 200_000
"""Releases recorded one by one (arrival, release time, release error, arrival number); later ones
are only counted (and the worst error kept)."""
DEFAULT_RELEASE = "timerfd,spin=50,fifo=10"
"""The release schedule by default: of the schedules bench/bench_netem.py compares, the lowest
median and, within the noise, the lowest p99; a longer spin (``--case release-sweep``: 100 to
500 us) lowers the median but not the p99, at about 7 % of a CPU per 100 us (docs/latency.md)."""
LATE_US = 200.0
"""A release error over this is counted as late in the report (the target at 1 kHz)."""


class NetemProxy:
    """UDP proxy on loopback: clients -> ``listen`` -> impaired -> ``forward``, and replies back.

    Forward packets go out of a second socket, so the target's replies come back to it; they are
    impaired with the reverse spec and sent to the last client address.
    """

    def __init__(
        self,
        listen,
        forward,
        spec: NetemSpec,
        reverse: NetemSpec | None = None,
        seed: int = 1,
        schedule: ReleaseSchedule | None = None,
        accept_from: set[tuple[str, int]] | None = None,
    ) -> None:
        # the link's senders (``--accept-from``; None: anyone): a datagram from another source is
        # counted (``foreign``) and dropped, so that the proxy neither relays a flood to the
        # receiver from an address the receiver trusts, nor sends the replies to whoever wrote last
        self.accept_from = accept_from
        self.foreign = 0
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.front.bind(listen)
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.back.bind((listen[0], 0))
        self.forward = forward
        self.client = None
        self.impair = {
            "forward": Impairment(spec, seed),
            "reverse": Impairment(reverse or NetemSpec(), seed + 1),
        }
        self.heap: list = []
        self.counter = 0
        self.schedule = schedule or parse_schedule(DEFAULT_RELEASE)
        self.waiter = Waiter(self.schedule, [self.front, self.back])
        self.released = 0
        self.late = 0
        self.worst_us = 0.0
        # the first RECORDS releases: arrival at the proxy and release time (monotonic s), the
        # release error (us), the datagram's arrival number (from 1)
        self.records = array("d")  # four values a release, flat: no Python object each
        self.tokens, self.filled_at = READ_BURST, time.monotonic()
        self.reads = self.most_reads_between_releases = 0  # reads since the heap was last looked at
        self.intake_pauses = 0  # times the proxy stopped reading because of READ_RATE
        self.priority_refused: str | None = None
        self.cpu_s = self.wall_s = 0.0
        self.stop = False

    @property
    def address(self):
        return self.front.getsockname()

    def _refill(self) -> float:
        """The intake bucket topped up to now (:data:`READ_RATE`); the datagrams it allows."""
        now = time.monotonic()
        self.tokens = min(READ_BURST, self.tokens + (now - self.filled_at) * READ_RATE)
        self.filled_at = now
        return self.tokens

    def _receive(self, sock) -> None:
        """Read at most ``READ_BUDGET`` datagrams from ``sock`` (and no more than the intake bucket
        holds) and queue their releases."""
        forward = sock is self.front
        impairment = self.impair["forward" if forward else "reverse"]
        allowed = min(READ_BUDGET, int(self._refill()))
        if allowed == 0:
            self.intake_pauses += 1
            return
        for _ in range(allowed):
            try:
                data, source = sock.recvfrom(65536)
            except OSError:  # nothing more to read (BlockingIOError), or the socket is gone
                return
            now = time.monotonic()
            self.tokens -= 1.0
            self.reads += 1
            if forward:
                if self.accept_from is not None and source not in self.accept_from:
                    self.foreign += 1
                    continue
                self.client = source
                target, out = self.forward, self.back
            elif self.client is None:
                continue
            elif source != self.forward:  # the back socket hears only from the link's receiver
                self.foreign += 1
                continue
            else:
                target, out = self.client, self.front
            for due, packet in impairment.schedule(data, now):
                self.counter += 1
                heapq.heappush(self.heap, (due, self.counter, packet, target, out, impairment, now))
                impairment.queued += 1

    def _release(self) -> None:
        """Send the datagram at the top of the heap and record its release error."""
        due, number, packet, target, out, impairment, arrived = heapq.heappop(self.heap)
        impairment.queued -= 1
        try:
            out.sendto(packet, target)
        except OSError:
            pass
        error_us = (time.monotonic() - due) * 1e6
        self.released += 1
        if error_us > LATE_US:
            self.late += 1
        if error_us > self.worst_us:
            self.worst_us = error_us
        if len(self.records) < 4 * RECORDS:
            self.records.extend((arrived, due, error_us, number))

    def _release_due(self) -> None:
        """When the next release is within the schedule's spin: spin to it, reading (within the
        budget) what arrives meanwhile, then release every datagram that is due."""
        if self.reads > self.most_reads_between_releases:
            self.most_reads_between_releases = self.reads
        self.reads = 0
        if not self.heap or self.heap[0][0] - time.monotonic() > self.schedule.spin_s:
            return
        sockets = (self.front, self.back)
        while time.monotonic() < self.heap[0][0]:
            for sock in sockets:
                self._receive(sock)
            if self.reads > self.most_reads_between_releases:
                self.most_reads_between_releases = self.reads
            self.reads = 0
        while self.heap and self.heap[0][0] <= time.monotonic():
            self._release()

    def _wake(self) -> tuple[float | None, bool]:
        """When to wake up (the next release time less the spin), and whether to listen to the
        sockets meanwhile: only when the intake bucket holds a whole ``READ_BUDGET``, else not
        before it does (under a flood, one wake-up per budget of datagrams, not one per datagram)."""
        wake = self.heap[0][0] - self.schedule.spin_s if self.heap else None
        if self._refill() >= READ_BUDGET:
            return wake, True
        refilled = self.filled_at + (READ_BUDGET - self.tokens) / READ_RATE
        return (refilled if wake is None else min(wake, refilled)), False

    def run(self, duration_s: float | None = None) -> None:
        self.front.setblocking(False)
        self.back.setblocking(False)
        self.priority_refused = self.waiter.apply()
        start, cpu = time.monotonic(), time.process_time()
        end = start + duration_s if duration_s else math.inf
        try:
            while not self.stop and time.monotonic() < end:
                for sock in self.waiter.wait(*self._wake()):
                    self._receive(sock)
                self._release_due()
        finally:
            self.wall_s += time.monotonic() - start
            self.cpu_s += time.process_time() - cpu

    def kernel_drops(self) -> int | None:
        """Datagrams the kernel dropped at the proxy's sockets (their buffers were full), from
        ``/proc/net/udp``; ``None`` where it cannot be read."""
        ports = {f"{sock.getsockname()[1]:04X}" for sock in (self.front, self.back)}
        try:
            lines = Path("/proc/net/udp").read_text().splitlines()[1:]
        except OSError:
            return None
        drops = 0
        for line in lines:
            fields = line.split()
            if len(fields) > 12 and fields[1].split(":")[1] in ports:
                drops += int(fields[-1])
        return drops

    def release_report(self) -> dict:
        """The release schedule and its errors: every release counted, the first ``RECORDS``
        recorded one by one (their percentiles)."""
        errors = np.frombuffer(self.records, dtype=float)[2::4]
        return {
            "schedule": self.schedule.name,
            "priority_refused": self.priority_refused,
            "released": self.released,
            "recorded": int(errors.size),
            "error_us": percentiles(errors, ("p50", "p90", "p99", "p999", "max"))
            | {"max": self.worst_us if self.released else None},
            f"late_over_{LATE_US:g}us": self.late,
            "wall_s": self.wall_s,
            "cpu_s": self.cpu_s,
            "intake_pauses": self.intake_pauses,
            "most_reads_between_releases": self.most_reads_between_releases,
            "kernel_drops": self.kernel_drops(),
            "cpu_fraction": self.cpu_s / self.wall_s if self.wall_s else None,
        }

    def report(self) -> dict:
        return {
            "forward": {"spec": self.impair["forward"].spec.text, **self.impair["forward"].stats.as_dict()},
            "reverse": {"spec": self.impair["reverse"].spec.text, **self.impair["reverse"].stats.as_dict()},
            "release": self.release_report(),
            "foreign": self.foreign,  # datagrams from a source that is not the link's: dropped
        }

    def save_records(self, path: Path) -> None:
        """The recorded releases as ``.npy``, one row each in release order: arrival at the proxy
        and release time (monotonic s), release error (us), arrival number (from 1)."""
        np.save(path, np.frombuffer(self.records, dtype=float).reshape(-1, 4))

    def close(self) -> None:
        self.front.close()
        self.back.close()
        self.waiter.close()


def main(argv: list[str] | None = None) -> int:
    from hil.realtime import options as checks  # one-line usage errors; the validators
    from hil.realtime.transport import parse_address

    parser = checks.Parser(
        prog="hil netem", description="a UDP proxy on loopback with one netem impairment per direction"
    )
    parser.add_argument(
        "--listen", required=True, type=checks.bind_address, help="HOST:PORT the senders send to"
    )
    parser.add_argument(
        "--forward", required=True, type=checks.peer_address, help="HOST:PORT the packets go on to"
    )
    parser.add_argument("--reverse", default="", help="spec for the replies (default: none)")
    parser.add_argument(
        "--accept-from",
        action="append",
        type=checks.peer_address,
        metavar="HOST:PORT",
        help="relay only datagrams from this sender (repeatable; default: from anyone); the others "
        "are counted (foreign) and dropped",
    )
    parser.add_argument(
        "--seed", type=checks.NON_NEGATIVE_INT, default=1, help="seed of the impairment's draws"
    )
    parser.add_argument("--duration", type=checks.POSITIVE, help="stop after this long (s)")
    parser.add_argument("--report", type=checks.output_file, help="write the statistics JSON here at the end")
    parser.add_argument(
        "--release",
        default=DEFAULT_RELEASE,
        help="release schedule: select|timerfd[,spin=US|busy][,slack=NS][,fifo=1-99] "
        f"(default {DEFAULT_RELEASE}; docs/latency.md)",
    )
    parser.add_argument(
        "--records",
        type=checks.output_file,
        help="write each release here (.npy rows: arrival s, release time s, error us, number)",
    )
    parser.add_argument(
        "spec", nargs="*", help="netem spec, e.g. delay 20ms 5ms 25%% distribution normal loss 1%%"
    )
    args = parser.parse_args(argv)
    try:
        spec, reverse = parse(" ".join(args.spec)), parse(args.reverse)
        listen, forward = parse_address(args.listen), parse_address(args.forward)
        accept_from = {parse_address(a) for a in args.accept_from} if args.accept_from else None
    except ValueError as exc:
        print(f"hil netem: {exc}", file=sys.stderr)
        return 2
    try:
        schedule = parse_schedule(args.release)
    except ValueError as exc:
        print(f"hil netem: --release: {exc}", file=sys.stderr)
        return 2
    if spec.steps is not None:
        print(
            "hil netem: 'steps N' is a lockstep delay applied by `hil run`, not by the proxy", file=sys.stderr
        )
        return 2
    proxy = NetemProxy(
        listen, forward, spec, reverse, seed=args.seed, schedule=schedule, accept_from=accept_from
    )
    try:
        refused = proxy.waiter.apply()
    except OSError as exc:
        print(f"hil netem: --release {args.release}: {exc}", file=sys.stderr)
        proxy.close()
        return 2
    if refused:
        print(f"hil netem: {refused}: running as a normal task", file=sys.stderr)

    def on_signal(signum, frame):
        proxy.stop = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    print(f"READY netem {proxy.address[0]}:{proxy.address[1]}", flush=True)
    try:
        proxy.run(args.duration)
    finally:
        if args.report:
            Path(args.report).write_text(json.dumps(proxy.report(), indent=2))
        if args.records:
            proxy.save_records(Path(args.records))
        proxy.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
