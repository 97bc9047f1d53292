"""``hil netem``: a UDP proxy on loopback with one :class:`hil.core.netem.Impairment` per direction.

It releases packets from a heap of due times with a timer that sleeps until shortly before the due
time and then spins, so the timer adds no jitter of its own. The spec's vocabulary and semantics
are tc-netem(8)'s, as :mod:`hil.core.netem` documents them.
"""

from __future__ import annotations

import heapq
import json
import math
import select
import signal
import socket
import sys
import time
from pathlib import Path

import numpy as np

from hil.core.netem import Impairment, NetemSpec, parse


class NetemProxy:
    """UDP proxy on loopback: clients -> ``listen`` -> impaired -> ``forward``, and replies back.

    Forward packets go out of a second socket, so the target's replies come back to it; they are
    impaired with the reverse spec and sent to the last client address. Release: a heap of due
    times; ``select`` until ``spin_s`` before the next, then spin.
    """

    def __init__(
        self,
        listen,
        forward,
        spec: NetemSpec,
        reverse: NetemSpec | None = None,
        seed: int = 1,
        spin_s: float = 500e-6,
    ) -> None:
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
        self.spin_s = spin_s
        self.schedule_errors_us: list[float] = []
        self.stop = False

    @property
    def address(self):
        return self.front.getsockname()

    def _receive(self, sock, direction: str) -> None:
        while True:
            try:
                data, source = sock.recvfrom(65536)
            except OSError:  # nothing more to read (BlockingIOError), or the socket is gone
                return
            now = time.monotonic()
            if direction == "forward":
                self.client = source
                target, out = self.forward, self.back
            else:
                if self.client is None:
                    continue
                target, out = self.client, self.front
            impairment = self.impair[direction]
            for due, packet in impairment.schedule(data, now):
                self.counter += 1
                heapq.heappush(self.heap, (due, self.counter, packet, target, out, direction))
                impairment.queued += 1

    def _release_due(self) -> None:
        while self.heap and self.heap[0][0] <= time.monotonic():
            due, _, packet, target, out, direction = heapq.heappop(self.heap)
            self.impair[direction].queued -= 1
            try:
                out.sendto(packet, target)
            except OSError:
                pass
            if len(self.schedule_errors_us) < 100_000:
                self.schedule_errors_us.append((time.monotonic() - due) * 1e6)

    def run(self, duration_s: float | None = None) -> None:
        self.front.setblocking(False)
        self.back.setblocking(False)
        end = time.monotonic() + duration_s if duration_s else math.inf
        socks = [self.front, self.back]
        while not self.stop and time.monotonic() < end:
            next_due = self.heap[0][0] if self.heap else time.monotonic() + 0.05
            wait = next_due - time.monotonic() - self.spin_s
            readable, _, _ = select.select(socks, [], [], max(0.0, min(wait, 0.05)))
            for sock in readable:
                self._receive(sock, "forward" if sock is self.front else "reverse")
            if self.heap and self.heap[0][0] - time.monotonic() <= self.spin_s:
                while self.heap and time.monotonic() < self.heap[0][0]:
                    for sock in socks:
                        self._receive(sock, "forward" if sock is self.front else "reverse")
                self._release_due()

    def report(self) -> dict:
        errors = np.asarray(self.schedule_errors_us)
        return {
            "forward": {"spec": self.impair["forward"].spec.text, **self.impair["forward"].stats.as_dict()},
            "reverse": {"spec": self.impair["reverse"].spec.text, **self.impair["reverse"].stats.as_dict()},
            "schedule_error_us": {
                "p50": float(np.percentile(errors, 50)) if errors.size else None,
                "p99": float(np.percentile(errors, 99)) if errors.size else None,
                "max": float(errors.max()) if errors.size else None,
            },
        }

    def close(self) -> None:
        self.front.close()
        self.back.close()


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
        "--seed", type=checks.NON_NEGATIVE_INT, default=1, help="seed of the impairment's draws"
    )
    parser.add_argument("--duration", type=checks.POSITIVE, help="stop after this long (s)")
    parser.add_argument("--report", type=checks.output_file, help="write the statistics JSON here at the end")
    parser.add_argument(
        "spec", nargs="*", help="netem spec, e.g. delay 20ms 5ms 25%% distribution normal loss 1%%"
    )
    args = parser.parse_args(argv)
    try:
        spec, reverse = parse(" ".join(args.spec)), parse(args.reverse)
        listen, forward = parse_address(args.listen), parse_address(args.forward)
    except ValueError as exc:
        print(f"hil netem: {exc}", file=sys.stderr)
        return 2
    if spec.steps is not None:
        print(
            "hil netem: 'steps N' is a lockstep delay applied by `hil run`, not by the proxy", file=sys.stderr
        )
        return 2
    proxy = NetemProxy(listen, forward, spec, reverse, seed=args.seed)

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
        proxy.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
