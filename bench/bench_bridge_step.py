"""The servo bridge's CPU per command, in process: ``ServoBridge.handle`` then ``process``. Prints JSON.

A real bridge (its options parsed as ``hil bridge`` parses them, its real UDP endpoint on
127.0.0.1, its row log) is fed a run of COMMAND datagrams, one step each, and its DELIVERED
answers go to a socket nobody reads (the kernel drops them when its buffer is full). Each case
times the same commands ``--repeats`` times, interleaved, with the thread's CPU clock (blocked
time is not counted), and reports microseconds per command, the best of the repeats, beside the
load average. The cases:

- ``bldc``: the demo's scenario (``demo_realtime``) with its BLDC servos (``--backend scenario``);
- ``ideal``: the same with ``--backend ideal`` (no servo dynamics, fault (6) exact);
- ``faults_only``: ``iv_b2_fault_c`` (no ``[servo]``: the ideal actuator with the fault schedule).

    python bench/bench_bridge_step.py                  # ~10 s
    python bench/bench_bridge_step.py --steps 20000 --repeats 5
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import tempfile
import time

import numpy as np

from hil.io.protocol import MessageType, encode, payload
from hil.realtime.node import Node
from hil.realtime.options import Parser
from servo_bridge.bridge import ServoBridge, add_arguments

CASES = {  # name: the bridge's options besides --bind, --plant, --out
    "bldc": ["--scenario", "demo_realtime", "--backend", "scenario"],
    "ideal": ["--scenario", "demo_realtime", "--backend", "ideal"],
    "faults_only": ["--scenario", "iv_b2_fault_c", "--backend", "scenario"],
}


def torques(steps: int) -> list[np.ndarray]:
    """The COMMAND values of steps 0..steps-1: a torque within the limit on every axis."""
    zero = np.zeros(3)
    out = []
    for step in range(steps):
        t = step * 1e-3
        torque = 1e5 * np.array([np.sin(3 * t), np.cos(2 * t), np.sin(5 * t + 1)])
        out.append(
            payload(
                MessageType.COMMAND,
                torque=torque,
                disturbance_estimate=zero,
                reference=zero,
                reference_rate=zero,
                bound=-np.ones(3),
            )  # fmt: skip
        )
    return out


def bridge(case: str, out: str, sink: socket.socket) -> ServoBridge:
    parser = Parser(prog="bench-bridge")
    add_arguments(parser)
    plant = f"127.0.0.1:{sink.getsockname()[1]}"
    args = parser.parse_args([*CASES[case], "--bind", "127.0.0.1:0", "--plant", plant, "--out", out])
    b = ServoBridge(args, Node("bridge", out))
    b.warm()  # compile, as main() does before READY
    return b


def one_pass(b: ServoBridge, data: list[bytes], source: tuple[str, int]) -> tuple[float, float]:
    """CPU us per command of ``handle`` (the link's checks, decode) and of ``process`` (the bound,
    the servos and faults, the send, the row) over ``data`` (steps from 0 again: the bridge takes
    the first as a plant reset, as it would)."""
    handle, process, clock = b.handle, b.process, time.thread_time_ns
    handling = processing = 0
    for datagram in data:
        start = clock()
        handle(datagram, source)
        middle = clock()
        queue, b.queue = b.queue, []
        for message, stamps in queue:
            process(message, stamps)
        handling, processing = handling + middle - start, processing + clock() - middle
    return handling / len(data) / 1e3, processing / len(data) / 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    options = parser.parse_args()
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    source = ("127.0.0.1", 40000)
    values = torques(options.steps)
    result: dict = {"steps": options.steps, "repeats": options.repeats, "cases": {}}
    with tempfile.TemporaryDirectory(prefix="bench-bridge-") as tmp:
        bridges = {c: bridge(c, os.path.join(tmp, c), sink) for c in options.cases}
        runs: dict[str, list[tuple[float, float]]] = {c: [] for c in options.cases}
        for r in range(options.repeats):  # interleaved: the host's noise falls on every case alike
            for case, b in bridges.items():
                # each repeat sends new sequence numbers: the link sees one continuous stream
                data = [
                    encode(MessageType.COMMAND, r * options.steps + k + 1, k, k * 1_000_000, values=v)
                    for k, v in enumerate(values)
                ]
                runs[case].append(one_pass(b, data, source))
        for case, b in bridges.items():
            result["cases"][case] = {
                "handle_us": round(min(h for h, _ in runs[case]), 2),
                "process_us": round(min(p for _, p in runs[case]), 2),
                "runs_us": [[round(h, 2), round(p, 2)] for h, p in runs[case]],
                "used": len(b.records.read()["step"]),
            }
            b.endpoint.close()
    result["load"] = os.getloadavg()[0]
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
