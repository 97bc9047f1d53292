"""What one datagram costs each bench process, piece by piece, in microseconds. Prints JSON.

The per-datagram path every process shares (``hil.io.protocol``, ``hil.realtime.transport``,
``hil.realtime.node``), timed in one process on real sockets of 127.0.0.1:

- ``encode``: one STATE datagram (header, 24 floats, CRC-32) from its ``(8, 3)`` values;
- ``decode``: its checks and a :class:`Message` with its own writable values;
- ``accept``: ``LinkStats.accept`` of in-order datagrams from one source (decode, the receiver's
  checks, the windows, the counters);
- ``send``: ``Endpoint.send`` (encode and ``sendto``), its receiver draining in between;
- ``receive``: a datagram already waiting: ``wait_readable`` then ``receive_all`` handing it to a
  handler that accepts it (the lockstep receive of ``--poll block``);
- ``round``: a send and that receive, one after the other (one hop's CPU at both ends);
- ``append``: ``RowLog.append`` of a plant row (9 parts, 38 columns).

Each figure is CPU time (this thread's clock), the least over ``--repeats`` rounds of ``--count``
calls: the machine may be shared (the load average is printed beside them), and CPU time counts
less of the others' work than wall time. Runs against any checkout, e.g. main for the figures
before a change: ``PYTHONPATH=/work/main python bench/bench_datagram.py``.

    python bench/bench_datagram.py                 # ~10 s
    python bench/bench_datagram.py --count 20000 --repeats 9
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from hil.io.protocol import FIELDS, LinkStats, MessageType, decode, encode
from hil.realtime.node import RowLog
from hil.realtime.transport import Endpoint

STATE = MessageType.STATE
EXPECT = {STATE}


def per_call_us(run, count: int, repeats: int) -> float:
    """The least over ``repeats`` of ``run(count)``'s CPU time per call (us): this thread's CPU
    clock, so the time other processes take the CPU is not counted (the least: the round their
    cache traffic disturbed least)."""
    figures = []
    for _ in range(repeats):
        start = time.thread_time()
        run(count)
        figures.append((time.thread_time() - start) / count * 1e6)
    return min(figures)


def cases(count: int, repeats: int) -> dict[str, float]:
    rng = np.random.default_rng(1)
    values = rng.normal(size=(len(FIELDS[STATE]), 3))
    sent = time.time_ns()
    data = encode(STATE, 7, 7, 7_000_000, values=values, send_time_ns=sent)
    stream = [encode(STATE, s, s, s * 1_000_000, values=values, send_time_ns=sent) for s in range(count)]
    out: dict[str, float] = {}

    def run_encode(n: int) -> None:
        for s in range(n):
            encode(STATE, s, s, 1_000_000, values=values, send_time_ns=sent)

    def run_decode(n: int) -> None:
        for _ in range(n):
            decode(data, EXPECT)

    source = ("127.0.0.1", 40000)

    def run_accept(n: int) -> None:
        link = LinkStats("state")  # a fresh link each round: the stream is in order from seq 0
        accept = link.accept
        for datagram in stream[:n]:
            accept(datagram, EXPECT, source)

    out["encode"] = per_call_us(run_encode, count, repeats)
    out["decode"] = per_call_us(run_decode, count, repeats)
    out["accept"] = per_call_us(run_accept, count, repeats)

    sender = Endpoint(("127.0.0.1", 0), "sender")
    receiver = Endpoint(("127.0.0.1", 0), "receiver")
    link = receiver.link("state")
    to = receiver.address
    taken = []

    def handle(datagram: bytes, src: tuple) -> None:
        message = link.accept(datagram, EXPECT, src)
        if message is not None:
            link.use(message)  # its sender is a peer (never rate-limited), as the processes do
            taken.append(message.step)

    step = [0]

    def one_send() -> None:
        sender.send("state", to, STATE, step[0], step[0] * 1_000_000, values=values)
        step[0] += 1

    def run_send(n: int) -> None:
        for i in range(n):
            one_send()
            if i % 64 == 63:  # drain unseen: the receiver's buffer never fills
                receiver.receive_all(lambda *_: None, budget=64)
        receiver.receive_all(lambda *_: None, budget=64)

    def run_receive(n: int) -> None:
        spent = 0.0
        for _ in range(n):
            one_send()
            start = time.thread_time()
            if receiver.wait_readable(0.02):
                receiver.receive_all(handle)
            spent += time.thread_time() - start
        run_receive.spent = spent  # type: ignore[attr-defined]

    def run_round(n: int) -> None:
        for _ in range(n):
            one_send()
            if receiver.wait_readable(0.02):
                receiver.receive_all(handle)

    out["send"] = per_call_us(run_send, count, repeats)
    figures = []
    for _ in range(repeats):
        run_receive(count)
        figures.append(run_receive.spent / count * 1e6)  # type: ignore[attr-defined]
    out["receive"] = min(figures)
    out["round"] = per_call_us(run_round, count, repeats)
    assert len(taken) == count * repeats * 2, (len(taken), link.as_dict())
    sender.close()
    receiver.close()

    with tempfile.TemporaryDirectory(prefix="bench-datagram-") as directory:
        names = [("step", 1), ("applied", 3), ("applied_step", 1), ("disturbance", 3), ("brakes", 3)]
        names += [("truth", 3 * len(FIELDS[STATE])), ("lateness_ns", 1), ("execution_ns", 1), ("failsafe", 1)]
        log = RowLog(Path(directory) / "rows", names)
        vector, truth = np.ones(3), np.ones((len(FIELDS[STATE]), 3))

        def run_append(n: int) -> None:
            append = log.append
            for k in range(n):
                append(k, vector, 1.0, vector, vector, truth, 2.0, 3.0, 0.0)

        out["append"] = per_call_us(run_append, count, repeats)
        log.read()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--count", type=int, default=5000, help="calls per round")
    parser.add_argument("--repeats", type=int, default=5, help="rounds; the median is printed")
    args = parser.parse_args()
    before = os.getloadavg()[0]
    figures = cases(args.count, args.repeats)
    print(
        json.dumps(
            {
                "us_per_call": {k: round(v, 3) for k, v in figures.items()},
                "count": args.count,
                "repeats": args.repeats,
                "load_average": [round(before, 2), round(os.getloadavg()[0], 2)],
                "cpus": os.cpu_count(),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
