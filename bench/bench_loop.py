"""How should lockstep be scheduled on a machine with fewer cores than processes? Prints JSON.

Each schedule runs the real processes (``run_bench``, lockstep) for three workloads, interleaved
over ``--repeats`` rounds so the host's noise falls on every schedule alike:

- ``demo_recorder``: the demo (9-DOF, BLDC servos) with the recorder writing MCAP (no Rerun);
- ``demo``: the same without the recorder;
- ``second_order``: the demo's scenario on the second-order plant, without the recorder.

The schedules (``--poll`` and where the processes run, :func:`hil.bench.launcher.cpu_plan`):

- ``shared_block``: plant, controller and bridge on the first CPU, blocking receives; the
  recorder on the other CPU (each hop is a hand-off on one CPU);
- ``shared_spin``: the same, each receive polls for 50 us before it blocks (``--poll spin``);
- ``shared_busy``: the same, polling with ``sched_yield`` (``--poll busy``);
- ``split_busy``: the real-time plan (plant alone on the first CPU, the rest on the other),
  polling with ``sched_yield``: the lockstep default before this benchmark;
- ``split_block``: the real-time plan with blocking receives.

Each schedule runs twice per round: with the CPUs held out of their idle halt (``hil run
--cpu-latency hold``, the default; :mod:`hil.realtime.cpu_latency`) and without (``off``, named
``SCHEDULE@idle``): on this kind of VM a halted vCPU is slow to wake, and every hop to the other
CPU pays it. The ring is measured both ways too.

Each figure is the plant's steady state (``lockstep_steady``: from step 1000 to the end):
simulated seconds per wall second and each step's wall time p50/p99. Beside them: the recorder's
message counts against each link's ``sent`` (every message recorded?), a bare ring of three
processes passing a 200-byte datagram on one CPU and on two (the floor of the hand-offs), and the
CPU time each process spends per step (``--cpu``: two durations, the difference over the steps).
The load average is printed with every figure: the machine may be shared.

    python bench/bench_loop.py                     # ~2 min
    python bench/bench_loop.py --repeats 3 --seconds 5 --cpu
"""

from __future__ import annotations

import argparse
import json
import os
import select
import socket
import tempfile
import time
from pathlib import Path

import numpy as np

from hil.bench.launcher import run_bench
from hil.bench.options import BenchOptions
from hil.realtime.cpu_latency import CpuLatency

SCHEDULES = {  # name: (cpu plan, --poll)
    "shared_block": ("shared", "block"),
    "shared_spin": ("shared", "spin"),
    "shared_busy": ("shared", "busy"),
    "split_busy": ("split", "busy"),
    "split_block": ("split", "block"),
}
WORKLOADS = {  # name: (plant model or None for the scenario's, recorder)
    "demo_recorder": (None, True),
    "demo": (None, False),
    "second_order": ("second_order", False),
}


CPU_LATENCY = ("hold", "off")  # hil run --cpu-latency (hil.realtime.cpu_latency)


def case_name(schedule: str, cpu_latency: str) -> str:
    """A schedule's name in the results: ``SCHEDULE`` with the CPUs held awake (hil run's default),
    ``SCHEDULE@idle`` with them left to halt when idle."""
    return schedule if cpu_latency == "hold" else f"{schedule}@idle"


def load() -> float:
    return os.getloadavg()[0]


def one_run(schedule: str, workload: str, seconds: float, out: Path, cpu_latency: str = "hold") -> dict:
    plan, poll = SCHEDULES[schedule]
    model, record = WORKLOADS[workload]
    options = BenchOptions(
        mode="lockstep",
        lockstep_schedule=plan,  # hil run --lockstep-schedule (cpu_plan)
        duration=seconds,
        rerun="off",
        out=str(out),
        record=record,
        poll=poll,
        plant_model=model,
        cpu_latency=cpu_latency,  # hil run --cpu-latency
    )
    before = load()
    s = run_bench(options, log=lambda *_: None)
    plant = json.loads((out / "plant.json").read_text())
    steady = plant.get("lockstep_steady") or {}
    step_us = steady.get("step_us") or {}
    row = {
        "sim_per_wall": steady.get("sim_per_wall"),
        "step_p50_us": step_us.get("p50"),
        "step_p99_us": step_us.get("p99"),
        "wall_time_s": s.get("wall_time_s"),
        "missed_frames": s.get("missed_frames"),
        "load": round((before + load()) / 2, 2),
    }
    if record:
        row["recorded"] = recorded_vs_sent(s)
    return row


def recorded_vs_sent(summary: dict) -> dict:
    """Each link's messages in the MCAP against the link's ``sent`` (the recorder's counts)."""
    messages = summary.get("recording", {}).get("messages", {})
    topics = {"state": "/plant/state", "command": "/controller/command", "delivered": "/bridge/delivered"}
    links = summary.get("links", {})
    out = {
        link: {"sent": links.get(link, {}).get("sent"), "recorded": messages.get(t)}
        for link, t in topics.items()
    }
    out["timing"] = {"steps": summary.get("steps"), "recorded": messages.get("/plant/timing")}
    return out


def cpu_per_step(seconds: float, out: Path) -> dict:
    """CPU time per lockstep step of each process (the default schedule, demo without recorder):
    the difference of two runs' CPU time (getrusage at exit) over the difference of their steps."""
    runs = []
    for i, duration in enumerate((1.0, 1.0 + seconds)):
        d = out / f"cpu{i}"
        s = run_bench(BenchOptions(mode="lockstep", duration=duration, rerun="off", out=str(d), record=False),
                      log=lambda *_: None)  # fmt: skip
        cpu = {
            n: json.loads((d / f"{n}.json").read_text()).get("cpu_s")
            for n in ("plant", "controller", "bridge")
        }
        runs.append((s["steps"], cpu))
    steps = runs[1][0] - runs[0][0]
    return {
        f"{name}_us": round((runs[1][1][name] - runs[0][1][name]) / steps * 1e6, 1)
        for name in runs[0][1]
        if runs[0][1][name] is not None and runs[1][1][name] is not None
    } | {"load": round(load(), 2)}


def ring(cpus: list[set[int]], mode: str, rounds: int = 3000, base: int = 0) -> dict:
    """Three processes pass a 200-byte datagram round a ring of UDP sockets on 127.0.0.1 (``block``,
    ``busy``: poll with sched_yield; ``spin``: poll 50 us, then select); p50/p99 of a round trip."""
    socks = []
    for _ in range(3):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", base))
        socks.append(s)
    addresses = [s.getsockname() for s in socks]

    def receive(s: socket.socket) -> bytes:
        if mode == "block":
            return s.recv(4096)
        end = time.perf_counter() + (1e9 if mode == "busy" else 50e-6)
        while True:
            try:
                return s.recv(4096, socket.MSG_DONTWAIT)
            except BlockingIOError:
                pass
            if mode == "busy":
                os.sched_yield()
            elif time.perf_counter() > end:
                select.select([s], [], [], 1.0)

    children = []
    for i in (1, 2):
        pid = os.fork()
        if pid == 0:  # a hop: pass everything on, stop after the empty datagram
            try:
                os.sched_setaffinity(0, cpus[i % len(cpus)])
                s, nxt = socks[i], addresses[(i + 1) % 3]
                while True:
                    data = receive(s)
                    s.sendto(data, nxt)
                    if not data:
                        break
            finally:
                os._exit(0)
        children.append(pid)
    previous = os.sched_getaffinity(0)
    os.sched_setaffinity(0, cpus[0])
    try:
        time.sleep(0.2)
        lat = np.empty(rounds)
        for r in range(rounds):
            t = time.perf_counter_ns()
            socks[0].sendto(b"x" * 200, addresses[1])
            receive(socks[0])
            lat[r] = time.perf_counter_ns() - t
        socks[0].sendto(b"", addresses[1])
        receive(socks[0])
    finally:
        os.sched_setaffinity(0, previous)
        for pid in children:
            os.waitpid(pid, 0)
        for s in socks:
            s.close()
    return {
        "p50_us": round(float(np.percentile(lat, 50)) / 1e3, 1),
        "p99_us": round(float(np.percentile(lat, 99)) / 1e3, 1),
        "load": round(load(), 2),
    }


def summarise(runs: list[dict]) -> dict:
    def median(key: str) -> float | None:
        values = [r[key] for r in runs if r.get(key) is not None]
        return round(float(np.median(values)), 2) if values else None

    return {
        "sim_per_wall": median("sim_per_wall"),
        "step_p50_us": median("step_p50_us"),
        "step_p99_us": median("step_p99_us"),
        "load": median("load"),
        "runs": runs,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--seconds", type=float, default=3.0, help="simulated seconds per run (steady from 1 s)"
    )
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--schedules", nargs="+", default=list(SCHEDULES), choices=list(SCHEDULES))
    parser.add_argument("--workloads", nargs="+", default=list(WORKLOADS), choices=list(WORKLOADS))
    parser.add_argument("--cpu", action="store_true", help="also the CPU time per step of each process")
    parser.add_argument(
        "--cpu-latency",
        nargs="+",
        default=list(CPU_LATENCY),
        choices=list(CPU_LATENCY),
        help="hil run --cpu-latency of each run: hold (the CPUs kept out of their idle halt), off; "
        "a schedule run with off is named SCHEDULE@idle (default: both, interleaved)",
    )
    args = parser.parse_args()
    cpus = sorted(os.sched_getaffinity(0))
    one, two = [{cpus[0]}], [{cpus[0]}, {cpus[-1]}]
    result: dict = {"cpus": len(cpus), "seconds": args.seconds, "repeats": args.repeats}
    result["ring"] = {}
    for mode in args.cpu_latency:
        with CpuLatency(mode) as held:
            result["ring"][mode] = {
                "one_cpu_block": ring(one, "block"),
                "one_cpu_busy": ring(one, "busy"),
                "one_cpu_spin": ring(one, "spin"),
                "two_cpus_block": ring(two, "block"),
                "cpu_latency": held,
            }
    cases = [(s, mode) for s in args.schedules for mode in args.cpu_latency]
    runs: dict[str, dict[str, list[dict]]] = {w: {case_name(*c): [] for c in cases} for w in args.workloads}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            for workload in args.workloads:
                for schedule, mode in cases:
                    name = case_name(schedule, mode)
                    out = Path(tmp) / f"{workload}-{name}-{r}"
                    runs[workload][name].append(one_run(schedule, workload, args.seconds, out, mode))
        if args.cpu:
            result["cpu_per_step"] = cpu_per_step(args.seconds, Path(tmp))
    result["lockstep"] = {w: {s: summarise(v) for s, v in by.items()} for w, by in runs.items()}
    result["best"] = {
        w: max(by, key=lambda s: result["lockstep"][w][s]["sim_per_wall"] or 0.0) for w, by in runs.items()
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
