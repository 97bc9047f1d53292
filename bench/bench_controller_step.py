"""The controller client's CPU time per step, in process: its Python around the law. Prints JSON.

A real :class:`controller_client.client.ControllerClient` (its real endpoint on 127.0.0.1, its row
logs in a temporary directory) is fed real STATE datagrams (``encode``) of a closed loop: the states
of a double integrator under the client's own commands (read back from a real socket), its
acceleration clipped to what the measurement gate accepts, so every step runs the law. Each step
is the client's work on one state: ``handle`` (decode, the link's checks, the envelope) and
``process`` (the gate, the reference, the law, the COMMAND's encode and send, the row logs).
Timed with this thread's CPU clock, so the host taking the CPU away is not counted; the load
average is printed beside each figure. ``--profile`` prints cProfile's top functions instead.

    python bench/bench_controller_step.py                      # ~20 s: all four laws, SMDO on
    python bench/bench_controller_step.py --steps 5000 --laws fpbsmc --smdo on off
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import tempfile
import time

import numpy as np

from controller_client.client import ControllerClient
from hil.io.protocol import FIELDS, INDEX, MessageType, decode, encode
from hil.realtime.node import Node
from hil.realtime.options import Parser


def _client(out: str, law: str, smdo: str, bridge: str, actuation: str | None) -> ControllerClient:
    from controller_client.client import add_arguments

    parser = Parser(prog="bench")
    add_arguments(parser)
    argv = ["--bind", "127.0.0.1:0", "--bridge", bridge, "--controller", law, "--smdo", smdo, "--out", out]
    if actuation:
        argv += ["--actuation", actuation]
    args = parser.parse_args(argv)
    client = ControllerClient(args, Node("controller", out))
    client.warm_up()
    client.reference.reset()
    return client


def run(law: str, smdo: str, steps: int, actuation: str | None = None, profile: bool = False) -> dict:
    """``steps`` steps of the client on a plant ``ddx = torque / I`` (clipped): CPU us per step."""
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    with tempfile.TemporaryDirectory() as out:
        client = _client(out, law, smdo, "{}:{}".format(*sink.getsockname()), actuation)
        inertia = np.diag(client.scenario.plant_inertia())
        source = ("127.0.0.1", 9)
        row = INDEX[MessageType.STATE]
        values = np.zeros((len(FIELDS[MessageType.STATE]), 3))
        attitude, rate, torque = np.full(3, 0.05), np.zeros(3), np.zeros(3)
        h = client.h
        cpu = np.empty(steps, dtype=np.int64)
        profiler = None
        if profile:
            import cProfile

            profiler = cProfile.Profile(time.thread_time)
            profiler.enable()
        for step in range(steps):
            values[row["attitude"]], values[row["attitude_rate"]] = attitude, rate
            values[row["body_rate"]], values[row["applied_torque"]] = rate, torque
            data = encode(MessageType.STATE, step + 1, step, round(step * h * 1e9), values=values)
            start = time.thread_time_ns()
            client.handle(data, source)
            message, client.pending = client.pending, None
            if message is not None:
                client.process(message, client.pending_stamps)
            cpu[step] = time.thread_time_ns() - start
            try:
                reply = decode(sink.recv(2048))
                torque = np.array(reply.field("torque"))
            except BlockingIOError:
                pass
            acceleration = np.clip(torque / inertia, -20.0, 20.0)  # within what the gate allows
            attitude = attitude + h * rate
            rate = rate + h * acceleration
        if profiler is not None:
            import pstats

            profiler.disable()
            pstats.Stats(profiler).sort_stats("tottime").print_stats(40)
        client.finish()
    sink.close()
    warm = cpu[min(100, steps // 10) :] / 1e3
    return {
        "law": law,
        "smdo": smdo,
        "actuation": actuation or "scenario",
        "steps": steps,
        "cpu_us_p50": round(float(np.median(warm)), 2),
        "cpu_us_mean": round(float(warm.mean()), 2),
        "load": os.getloadavg()[0],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--laws", nargs="+", default=["fpbsmc", "smc", "bsmc", "pbc"])
    parser.add_argument("--smdo", nargs="+", default=["on"], choices=["on", "off"])
    parser.add_argument("--actuation", default=None, choices=["ideal", "limited", "brakes"])
    parser.add_argument("--profile", action="store_true", help="cProfile (thread CPU clock) instead")
    a = parser.parse_args()
    results = [run(law, smdo, a.steps, a.actuation, a.profile) for law in a.laws for smdo in a.smdo]
    print(json.dumps({"cpus": os.cpu_count(), "results": results}, indent=2))


if __name__ == "__main__":
    main()
