"""The netem proxy's release error at 1,000 datagrams/s on loopback, per release schedule; prints JSON.

**Release error** (per datagram): the monotonic clock read just after the proxy's ``sendto``
returned, minus the datagram's scheduled release time (its arrival at the proxy plus the delay the
spec drew). The proxy records it for every datagram (``--records``). The receiver checks it from
outside: its arrival time minus (the sender's stamp + the delay) is the release error plus the two
loopback hops, and it must never be negative.

One run compares the release schedules (``netem_proxy/release.py``) in interleaved rounds, each a
real proxy process between a real sender and a real receiver, pinned as ``hil run`` would pin
them on this machine (sender on the first CPU with the plant, proxy and receiver on the others),
with ``delay 20ms`` (``--spec``). A ``direct`` leg (no proxy) gives the bare path. Then the
default schedule again with the proxy free to run on any CPU (``unpinned``), and while a second
process floods the proxy (``flood``). ``hil host-check``
runs before and after; the load average is printed beside each leg. Target: release error p99
<= 200 us at 1,000 datagrams/s.

``python bench/bench_netem.py`` takes about 2 min (``--seconds 2 --rounds 2``).

``--case release-sweep --rounds 3`` (about 2.5 min; 1.5 min with the default 2 rounds): the
spin before each release (:data:`SWEEP`: 50 to 500 us as SCHED_FIFO 10, and busy polling), then
the ``--placement``
schedules beside a loop stand-in (:data:`PLACEMENTS`), interleaved; per setting each round's
p50/p99/p99.9 release error, the proxy's CPU share over the stream and the load average, with
their median and spread; ``cheapest_meeting_200us``: the schedule with the least CPU whose median
p99 meets 200 us within ``--cpu-budget`` (20 % of a CPU), or ``null``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hil.bench.options import free_ports
from hil.core.netem import parse
from hil.realtime.cpu_latency import CpuLatency
from hil.realtime.timing import percentiles
from host_check.check import host_check
from netem_proxy.proxy import DEFAULT_RELEASE, NetemProxy

SCHEDULES = (
    "select,spin=0",  # select with the timeout to the release time (the kernel's 50 us slack)
    "select,spin=0,slack=1",  # the same with a 1 ns timer slack
    "select,spin=500",  # select to 500 us before, then spin (the proxy's schedule until now)
    "timerfd,spin=0",  # a timerfd at the release time, no spin
    "timerfd,spin=50",  # a timerfd 50 us before, then spin
    "timerfd,busy",  # busy polling: a whole CPU
    "select,spin=0,fifo=10",  # SCHED_FIFO 10 (a real-time task has no timer slack)
    "timerfd,spin=0,fifo=10",
    "timerfd,spin=50,fifo=10",  # the proxy's default
)
SWEEP = (
    "timerfd,spin=50,fifo=10",
    "timerfd,spin=100,fifo=10",
    "timerfd,spin=150,fifo=10",
    "timerfd,spin=200,fifo=10",
    "timerfd,spin=300,fifo=10",
    "timerfd,spin=500,fifo=10",
    "timerfd,busy",  # a normal task: busy polling as SCHED_FIFO would starve its CPU's other tasks
)
"""``--case release-sweep``: the spin before each release, then busy polling."""
PLACEMENTS = ("loop-same-cpu", "loop-other-cpu", "busy-poll-same-cpu")
"""``--case release-sweep``'s placements of the proxy against a loop stand-in (:func:`_loop`):
a lockstep hand-off chain on the proxy's CPU (``hil run --mode lockstep``'s shared plan puts the
proxies there, with the bridge) or on the other CPU, and a busy-polling task on the proxy's CPU
(the real-time plan's controller, which polls by default, beside the proxies on CPU 1)."""
KEYS = ("p50", "p90", "p99", "p999", "max")
HEADER = struct.Struct("<Iq")  # sequence number, send time (monotonic ns)


def _cpus() -> tuple[set[int], set[int]]:
    """The sender's CPU (the plant's in ``hil run``) and the others (the proxy's, the receiver's)."""
    cpus = sorted(os.sched_getaffinity(0))
    return ({cpus[0]}, set(cpus[1:])) if len(cpus) > 1 else (set(cpus), set(cpus))


def _receive(port_queue, n: int, path: str, cpus: set[int]) -> None:
    """Receiver process: for each datagram its arrival minus its send stamp (us), by sequence number."""
    os.sched_setaffinity(0, cpus)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    sock.bind(("127.0.0.1", 0))
    port_queue.put(sock.getsockname()[1])
    sock.settimeout(30.0)  # the proxy's start-up (its imports) on a loaded host
    latency = np.full(n, np.nan)
    copies = np.zeros(n, dtype=int)
    distinct = 0
    while distinct < n:  # then stop at once: the proxy's CPU share is not diluted by a tail
        try:
            data = sock.recv(64)
        except TimeoutError:
            break
        if len(data) != HEADER.size:
            continue  # a flood's datagram
        k, sent = HEADER.unpack(data)
        if 0 <= k < n:
            latency[k] = (time.monotonic_ns() - sent) / 1e3
            distinct += copies[k] == 0
            copies[k] += 1
            sock.settimeout(2.0)
    np.savez(path, latency=latency, copies=copies)


def _flood(port: int, seconds: float, cpus: set[int]) -> None:
    """Flood process: 8-byte datagrams to the proxy as fast as one process can send them."""
    os.sched_setaffinity(0, cpus)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    end = time.monotonic() + seconds
    payload = b"flood!!!"
    while time.monotonic() < end:
        for _ in range(100):
            sock.sendto(payload, ("127.0.0.1", port))


def _loop(kind: str, seconds: float, cpus: set[int]) -> None:
    """A stand-in for the control loop on ``cpus`` for ``seconds``: ``lockstep``, two processes
    handing one datagram back and forth on loopback as fast as they can (blocking reads: each hop
    a wake-up, as the plant, controller and bridge hand off a lockstep step), or ``busy``, one
    process polling a non-blocking socket (the real-time controller's default)."""
    os.sched_setaffinity(0, cpus)
    end = time.monotonic() + seconds
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    a.bind(("127.0.0.1", 0))
    if kind == "busy":
        a.setblocking(False)
        while time.monotonic() < end:
            try:
                a.recv(64)
            except BlockingIOError:
                pass
        return
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b.bind(("127.0.0.1", 0))
    a.settimeout(1.0)
    b.settimeout(1.0)
    if os.fork() == 0:  # the peer: echo until the datagrams stop
        try:
            while True:
                b.sendto(b.recv(64), a.getsockname())
        except OSError:
            os._exit(0)
    a.sendto(b"step", b.getsockname())
    while time.monotonic() < end:
        a.sendto(a.recv(64), b.getsockname())
    os.wait()


def _cpu_ns(pid: int) -> int:
    """The time the process's threads have run on a CPU (ns; ``/proc/PID/task/*/schedstat``)."""
    total = 0
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            total += int((task / "schedstat").read_text().split()[0])
        except (OSError, ValueError, IndexError):
            pass
    return total


def _proxy(schedule: str, spec: str, forward_port: int, tmp: Path, name: str, cpus: set[int]):
    port = free_ports(1)[0]
    command = [
        sys.executable,
        "-m",
        "netem_proxy.proxy",
        "--listen",
        f"127.0.0.1:{port}",
        "--forward",
        f"127.0.0.1:{forward_port}",
        "--release",
        schedule,
        "--report",
        str(tmp / f"{name}.json"),
        "--records",
        str(tmp / f"{name}.npy"),
        *spec.split(),
    ]
    proc = subprocess.Popen(
        command, stdout=subprocess.PIPE, text=True, preexec_fn=lambda: os.sched_setaffinity(0, cpus)
    )
    line = proc.stdout.readline()
    if not line.startswith("READY"):
        proc.kill()
        raise RuntimeError(f"proxy {schedule!r} did not start: {line!r}")
    return proc, port


def leg(name: str, schedule: str | None, args, tmp: Path, variant: str = "") -> dict:
    """One sender, one receiver, and a proxy with ``schedule`` (``None``: direct) for ``args.seconds``,
    on the receiver's CPUs. ``variant``: ``unpinned`` (the proxy on any CPU), ``flood`` (a second
    process floods it), or one of :data:`PLACEMENTS` (a loop stand-in beside it or on the sender's
    CPU). The proxy's CPU share is its CPU time over the stream's wall time, from the first
    datagram sent to the last one's release time."""
    flood, unpinned = variant == "flood", variant == "unpinned"
    sender_cpus, other_cpus = _cpus()
    n = int(args.rate * args.seconds)
    queue: multiprocessing.Queue = multiprocessing.Queue()
    result = tmp / f"{name}.npz"
    receiver = multiprocessing.Process(target=_receive, args=(queue, n, str(result), other_cpus))
    receiver.start()
    port = queue.get(timeout=30)
    proc = None
    if schedule is not None:
        proxy_cpus = sender_cpus | other_cpus if unpinned else other_cpus
        proc, port = _proxy(schedule, args.spec, port, tmp, name, proxy_cpus)
    loop = None
    if variant in PLACEMENTS:  # once the proxy is up: its start-up does not compete with the loop
        kind = "busy" if variant.startswith("busy") else "lockstep"
        cpus = sender_cpus if variant.endswith("other-cpu") else other_cpus
        loop = multiprocessing.Process(target=_loop, args=(kind, args.seconds + 3.0, cpus))
        loop.start()
        time.sleep(0.05)  # running
    flooder = None
    if flood:
        flooder = multiprocessing.Process(target=_flood, args=(port, args.seconds, sender_cpus))
        flooder.start()
    load = os.getloadavg()[0]
    os.sched_setaffinity(0, sender_cpus)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cpu_at_start = _cpu_ns(proc.pid) if proc is not None else 0
    start = time.monotonic()
    for k in range(n):  # paced by sleeping to an absolute schedule: a 1 kHz offer, not a spinning CPU
        remaining = start + k / args.rate - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)
        sender.sendto(HEADER.pack(k, time.monotonic_ns()), ("127.0.0.1", port))
    stream_s = time.monotonic() - start
    if proc is not None:  # until the last release is due
        time.sleep(parse(args.spec).delay_s)
        stream_s = time.monotonic() - start
        stream_cpu_s = (_cpu_ns(proc.pid) - cpu_at_start) / 1e9
    os.sched_setaffinity(0, sender_cpus | other_cpus)
    if loop is not None:
        loop.kill()
        loop.join(10)
    if flooder is not None:
        flooder.join(30)
    receiver.join(60)
    got = np.load(result)
    out: dict = {"load_average": load}
    excess = got["latency"]
    if proc is not None:
        time.sleep(0.1)
        proc.terminate()
        proc.wait(10)
        report = json.loads((tmp / f"{name}.json").read_text())
        records = np.load(tmp / f"{name}.npy")
        delay_us = parse(args.spec).delay_s * 1e6
        excess = excess - delay_us
        forward = report["forward"]
        out |= {
            "release_error_us": percentiles(records[:, 2], KEYS),
            "late_over_200us": report["release"]["late_over_200us"],
            "released": report["release"]["released"],
            "proxy_cpu_fraction": stream_cpu_s / stream_s,
            "proxy_cpu_fraction_whole_run": report["release"]["cpu_fraction"],
            "proxy_cpu_us_per_datagram": report["release"]["cpu_s"] * 1e6 / max(1, forward["packets"]),
            "limit_drops": forward["limit_drops"],
            "released_before_time": int(np.count_nonzero(records[:, 2] < 0)),
            "released_out_of_order": int(np.count_nonzero(np.diff(records[:, 1]) < 0)),
        }
    out |= {
        "received": int(np.count_nonzero(got["copies"])),
        "duplicates": int(np.count_nonzero(got["copies"] > 1)),
        "receiver_excess_us" if proc is not None else "one_way_us": percentiles(excess, KEYS),
        "receiver_before_release_time": int(np.count_nonzero(excess < 0)) if proc is not None else 0,
    }
    return out


def per_datagram_work(n: int = 20_000) -> dict:
    """The proxy's own Python work per datagram (us of CPU), with no waiting: batches of 16
    datagrams are sent to an in-process proxy (``delay 0``), read, queued and released."""
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    proxy = NetemProxy(("127.0.0.1", 0), sink.getsockname(), parse(""))
    proxy.front.setblocking(False)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    payload = bytes(120)  # about a STATE datagram
    cpu = send_cpu = 0.0
    for _ in range(n // 16):
        t0 = time.process_time()
        for _ in range(16):
            sender.sendto(payload, proxy.address)
        t1 = time.process_time()
        proxy._receive(proxy.front)
        while proxy.heap:
            proxy._release()
        cpu += time.process_time() - t1
        send_cpu += t1 - t0
        sink.setblocking(False)
        try:
            while True:
                sink.recv(256)
        except BlockingIOError:
            pass
    proxy.close()
    return {"cpu_us_per_datagram": cpu * 1e6 / n, "sender_sendto_us": send_cpu * 1e6 / n}


def _median(legs: list[dict], path: tuple[str, str]) -> float | None:
    values = [leg[path[0]][path[1]] for leg in legs if path[0] in leg and leg[path[0]][path[1]] is not None]
    return float(np.median(values)) if values else None


def _host(h: dict) -> dict:
    return {
        "longest_stall_ms": h["longest_stall_ms"],
        "timer_lateness_us": h["timer"]["lateness_us"],
        "lost_fraction": {cpu: s["lost_fraction"] for cpu, s in h["spin"].items()},
        "fit_for_1khz": h["fit_for_1khz"],
    }


def _figures(runs: list[dict]) -> dict:
    """One setting's rounds: each round's p50/p99/p99.9 release error, CPU share and load average,
    and the median and spread (lowest, highest) of each."""
    rounds = [
        {
            "p50_us": r["release_error_us"]["p50"],
            "p99_us": r["release_error_us"]["p99"],
            "p999_us": r["release_error_us"]["p999"],
            "cpu_fraction": r["proxy_cpu_fraction"],
            "load_average": r["load_average"],
            "late_over_200us": r["late_over_200us"],
            "released_before_time": r["released_before_time"],
        }
        for r in runs
    ]
    out: dict = {"rounds": rounds}
    for key in ("p50_us", "p99_us", "p999_us", "cpu_fraction", "load_average"):
        values = [r[key] for r in rounds if r[key] is not None]
        out[key] = (
            {"median": float(np.median(values)), "low": min(values), "high": max(values)} if values else None
        )
    return out


def _case(schedule: str, cpu_latency: str) -> str:
    """A swept schedule's name: as it is with the CPUs held out of their idle halt (``hold``, as
    ``hil run`` runs the proxy by default), ``SCHEDULE@idle`` with them left to halt."""
    return schedule if cpu_latency == "hold" else f"{schedule}@idle"


def release_sweep(args) -> dict:
    """``--case release-sweep``: :data:`SWEEP` and the :data:`PLACEMENTS` of ``--placement``
    schedules, interleaved in ``--rounds`` rounds; the cheapest schedule whose median p99 meets
    200 us at a CPU share of at most ``--cpu-budget``."""
    host_before = host_check(args.host_seconds)
    placed = [(s, v) for s in args.placement for v in PLACEMENTS]
    swept = [(s, mode) for s in args.schedules for mode in args.cpu_latency]
    legs: dict[str, list[dict]] = {_case(s, mode): [] for s, mode in swept}
    legs |= {f"{s} ({v})": [] for s, v in placed}
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for r in range(args.rounds):
            for i, (schedule, mode) in enumerate(swept):
                with CpuLatency(mode):  # as hil run --cpu-latency holds it for a run
                    legs[_case(schedule, mode)].append(leg(f"s{i}-{r}", schedule, args, tmp))
            with CpuLatency(args.cpu_latency[0]):
                for i, (schedule, variant) in enumerate(placed):
                    legs[f"{schedule} ({variant})"].append(leg(f"p{i}-{r}", schedule, args, tmp, variant))
    host_after = host_check(args.host_seconds)
    table = {name: _figures(runs) for name, runs in legs.items()}
    meets = [
        name
        for name in (_case(s, mode) for s, mode in swept)
        if table[name]["p99_us"]["median"] <= 200.0
        and table[name]["cpu_fraction"]["median"] <= args.cpu_budget
    ]
    pick = min(meets, key=lambda name: table[name]["cpu_fraction"]["median"]) if meets else None
    return {
        "benchmark": "netem_release_sweep",
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
        "rate_pps": args.rate,
        "spec": args.spec,
        "seconds_per_leg": args.seconds,
        "rounds": args.rounds,
        "cpu_budget": args.cpu_budget,
        "host_before": _host(host_before),
        "host_after": _host(host_after),
        "summary": table,
        "cheapest_meeting_200us": pick,
        "cpu_latency": args.cpu_latency,
        "default": args.default,
        "targets": {
            "release_error_p99_le_200us": {
                "schedule": args.default,
                "value_us": table.get(args.default, {}).get("p99_us", {}).get("median"),
                "met": args.default in meets,
            }
        },
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=1000.0, help="datagrams per second (1000)")
    parser.add_argument("--seconds", type=float, default=2.0, help="length of each leg (2 s)")
    parser.add_argument("--rounds", type=int, default=2, help="interleaved rounds (2)")
    parser.add_argument("--spec", default="delay 20ms", help="the proxy's netem spec ('delay 20ms')")
    parser.add_argument(
        "--case",
        choices=("schedules", "release-sweep"),
        default="schedules",
        help="schedules: the release schedules, unpinned and a flood (default); release-sweep: the "
        "spin before each release and busy polling, the proxy beside a loop stand-in or not",
    )
    parser.add_argument(
        "--schedules", nargs="*", help="release schedules to compare (default: the case's list)"
    )
    parser.add_argument(
        "--placement",
        nargs="*",
        help=f"release-sweep: schedules run in each placement of {', '.join(PLACEMENTS)} "
        "(default: the default schedule)",
    )
    parser.add_argument(
        "--cpu-budget",
        type=float,
        default=0.20,
        help="release-sweep: the most CPU share a pick may take (0.20)",
    )
    parser.add_argument("--default", default=DEFAULT_RELEASE, help="the schedule for the flood leg")
    parser.add_argument(
        "--cpu-latency",
        nargs="+",
        choices=("hold", "off"),
        default=["hold", "off"],
        help="release-sweep: each schedule with the CPUs held out of their idle halt (hold, as hil run "
        "does) and without (off: named SCHEDULE@idle); the placements with the first (default: both)",
    )
    parser.add_argument("--host-seconds", type=float, default=2.0, help="host check before and after (2 s)")
    args = parser.parse_args(argv)
    if args.case == "release-sweep":
        args.schedules = args.schedules or list(SWEEP)
        args.placement = [args.default] if args.placement is None else args.placement
        print(json.dumps(release_sweep(args), indent=2))
        return
    args.schedules = args.schedules or list(SCHEDULES)
    host_before = host_check(args.host_seconds)
    variants = {f"{args.default} ({v})": v for v in ("unpinned",)}
    legs: dict[str, list[dict]] = {name: [] for name in ["direct", *args.schedules, *variants, "flood"]}
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for r in range(args.rounds):
            legs["direct"].append(leg(f"direct-{r}", None, args, tmp))
            for i, schedule in enumerate(args.schedules):
                legs[schedule].append(leg(f"s{i}-{r}", schedule, args, tmp))
            for label, variant in variants.items():
                legs[label].append(leg(f"{variant}-{r}", args.default, args, tmp, variant))
            legs["flood"].append(leg(f"flood-{r}", args.default, args, tmp, "flood"))
    work = per_datagram_work()
    host_after = host_check(args.host_seconds)
    table = {
        name: {
            "release_error_p99_us_median": _median(runs, ("release_error_us", "p99")),
            "release_error_p50_us_median": _median(runs, ("release_error_us", "p50")),
            "cpu_fraction": float(np.median([r.get("proxy_cpu_fraction") or 0.0 for r in runs])),
        }
        for name, runs in legs.items()
        if name != "direct"
    }
    best = min(
        (name for name in args.schedules if table[name]["release_error_p99_us_median"] is not None),
        key=lambda name: table[name]["release_error_p99_us_median"],
    )
    default_p99 = table.get(args.default, {}).get("release_error_p99_us_median")

    print(
        json.dumps(
            {
                "benchmark": "netem_release",
                "rate_pps": args.rate,
                "spec": args.spec,
                "seconds_per_leg": args.seconds,
                "rounds": args.rounds,
                "host_before": _host(host_before),
                "host_after": _host(host_after),
                "proxy_work_per_datagram": work,
                "summary": table,
                "legs": legs,
                "best": best,
                "targets": {
                    "release_error_p99_le_200us": {
                        "schedule": args.default,
                        "value_us": default_p99,
                        "met": default_p99 is not None and default_p99 <= 200.0,
                    }
                },
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
