"""The plant server's own CPU per lockstep step, in one process, without its peers. Prints JSON.

A real :class:`plant_server.server.PlantServer` (its endpoint bound on 127.0.0.1, its row logs)
steps as ``run_lockstep`` does: ``send_state``, the DELIVERED reply read and handled
(``receive_all`` -> ``handle``), ``advance``, ``send_timing``. The reply comes from a socket in
this process that answers each STATE with a DELIVERED for its step (a fixed torque), so the
figure is the plant's share of the loop alone, free of the controller's and the bridge's CPU and
of the scheduler's hand-offs (``bench/bench_loop.py --cpu`` measures the whole loop). The time is
this thread's CPU clock around the plant's calls only; the answering socket's work is outside
it. The cases run interleaved over ``--repeats`` rounds, and the load average is printed beside
each figure (the machine may be shared).

    python bench/bench_plant_step.py                    # ~30 s
    python bench/bench_plant_step.py --steps 5000 --repeats 5
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import socket
import tempfile
import time
from pathlib import Path

import numpy as np

from hil.io.protocol import FIELDS, MessageType, decode, encode

CASES = {  # name: (scenario, plant model or None for the scenario's, --actuation or None)
    "demo": ("demo_realtime", None, None),
    "second_order": ("demo_realtime", "second_order", None),
    "demo_brakes": ("demo_brakes", None, None),
}


def build(case: str, out: Path, controller: tuple[str, int]):
    from hil.realtime.node import Node
    from hil.realtime.options import Parser
    from plant_server.server import PlantServer, add_arguments, warm_actuation

    scenario, model, actuation = CASES[case]
    argv = ["--scenario", scenario, "--mode", "lockstep", "--autostart", "--out", str(out)]
    argv += ["--bind", "127.0.0.1:0", "--controller", "{}:{}".format(*controller)]
    argv += ["--plant-model", model] if model else []
    argv += ["--actuation", actuation] if actuation else []
    parser = Parser(prog="bench")
    add_arguments(parser)
    args = parser.parse_args(argv)
    node = Node("plant", out)
    node.log.setLevel(logging.WARNING)  # the events (a peer's first datagram) are not the figure
    server = PlantServer(args, node)
    warm_actuation(server.plant, server.actuation, server.h)
    return server


def run(case: str, steps: int) -> dict:
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    peer.settimeout(2.0)
    with tempfile.TemporaryDirectory() as tmp:
        server = build(case, Path(tmp), peer.getsockname())
        torque = np.zeros((len(FIELDS[MessageType.DELIVERED]), 3))
        torque[0] = (0.0, 0.0, 1e3)
        cpu = time.thread_time_ns
        spent = np.empty(steps)
        steps = min(steps, server.steps)
        for k in range(steps):
            t0 = cpu()
            server.send_state(k)
            t1 = cpu()
            state = decode(peer.recv(4096))  # the peer's work: not counted
            reply = encode(MessageType.DELIVERED, k, state.step, state.sim_time_ns, values=torque)
            peer.sendto(reply, server.endpoint.address)
            t2 = cpu()
            while server.latest_step < k:
                if server.endpoint.wait_readable(1.0):
                    server.endpoint.receive_all(server.handle)
            chosen, failsafe = server.chosen_torque()
            server.advance(k, chosen, k, failsafe)
            server.send_timing(k)
            server.k += 1
            spent[k] = (t1 - t0) + (cpu() - t2)
        server.endpoint.close()
        for log in (server.rows, server.replies):
            log.read()
    peer.close()
    steady = spent[min(1000, steps // 2) : steps]
    return {
        "p50_us": round(float(np.median(steady)) / 1e3, 2),
        "mean_us": round(float(steady.mean()) / 1e3, 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=4000, help="steps per run (the first 1000 are warm-up)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    args = parser.parse_args()
    runs: dict[str, list[dict]] = {case: [] for case in args.cases}
    for _ in range(args.repeats):
        for case in args.cases:
            before = os.getloadavg()[0]
            row = run(case, args.steps)
            row["load"] = round((before + os.getloadavg()[0]) / 2, 2)
            runs[case].append(row)
    result = {
        case: {
            "cpu_us_per_step_p50": round(float(np.median([r["p50_us"] for r in rows])), 2),
            "cpu_us_per_step_mean": round(float(np.median([r["mean_us"] for r in rows])), 2),
            "runs": rows,
        }
        for case, rows in runs.items()
    }
    print(json.dumps({"steps": args.steps, "repeats": args.repeats, **result}, indent=2))


if __name__ == "__main__":
    main()
