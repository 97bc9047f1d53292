"""How much this machine itself stalls a real-time loop, before any of the bench runs (cyclictest's idea).

A 1 kHz loop on a shared or virtual machine is only as good as the CPU time it is given. When the
bench misses its bound, the first question is whether the host took the CPU away. This answers it
without the bench: nothing but the probes runs.

- **Spin probe**, one process pinned to each CPU: a tight loop reads the monotonic clock; every
  gap between two reads longer than ``threshold_us`` is time this process did not run (the host
  preempted the vCPU, or the kernel ran something else). Run on all CPUs at once.
- **Timer probe**, alone: sleeps to an absolute 1 ms schedule, as the plant's ``sleep`` timer does,
  and records how late each wake-up is.
- The CPU steal time from ``/proc/stat`` over the spin phase, where the kernel reports it.

The verdict compares the longest stall with ``hil.realtime.timing.STALL_MS`` (10 ms): a stall that long is
enough to cost the FPBSMC its bound (docs/latency.md).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from hil.realtime.cpu_latency import CpuLatency
from hil.realtime.cpu_latency import describe as describe_cpu_latency
from hil.realtime.timing import STALL_MS, percentiles

TOP = 10  # the longest gaps listed


def spin_probe(seconds: float, threshold_us: float = 500.0) -> dict:
    """Read the clock in a tight loop for ``seconds``; every gap over ``threshold_us`` is a stall."""
    clock = time.perf_counter_ns
    threshold = int(threshold_us * 1e3)
    gaps: list[int] = []
    reads = 0
    start = last = clock()
    end = start + int(seconds * 1e9)
    while last < end:
        now = clock()
        if now - last > threshold:
            gaps.append(now - last)
        last = now
        reads += 1
    total_ns = last - start
    gaps_ms = np.asarray(gaps, dtype=float) / 1e6
    return {
        "seconds": total_ns / 1e9,
        "reads": reads,
        "threshold_us": threshold_us,
        "gaps": int(gaps_ms.size),
        "gaps_over_1ms": int(np.count_nonzero(gaps_ms > 1.0)),
        "gaps_over_10ms": int(np.count_nonzero(gaps_ms > STALL_MS)),
        "longest_ms": float(gaps_ms.max()) if gaps_ms.size else 0.0,
        "longest_gaps_ms": sorted((round(float(g), 3) for g in gaps_ms), reverse=True)[:TOP],
        "lost_fraction": float(gaps_ms.sum() / (total_ns / 1e6)) if total_ns else 0.0,
    }


def timer_probe(seconds: float, period_us: float = 1000.0) -> dict:
    """Sleep to an absolute schedule of ``period_us``; the lateness of each wake-up (us)."""
    clock = time.monotonic_ns
    period = int(period_us * 1e3)
    steps = max(1, int(seconds * 1e9 / period))
    lateness = np.empty(steps)
    t0 = clock() + period
    for k in range(steps):
        deadline = t0 + k * period
        remaining = deadline - clock()
        if remaining > 0:
            time.sleep(remaining / 1e9)
        lateness[k] = (clock() - deadline) / 1e3
    return {
        "period_us": period_us,
        "wake_ups": steps,
        "lateness_us": percentiles(lateness),
        "late_over_10ms": int(np.count_nonzero(lateness > STALL_MS * 1e3)),
    }


def cpu_steal_ticks() -> int | None:
    """The kernel's cumulative steal time over all CPUs (clock ticks), or None where not reported."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
    except OSError:
        return None
    return int(fields[8]) if fields[0] == "cpu" and len(fields) > 8 else None


def _probe_command(kind: str, seconds: float) -> list[str]:
    return [sys.executable, "-m", "host_check.check", "--probe", kind, "--seconds", str(seconds)]


def _run_probe(kind: str, seconds: float, cpu: int | None) -> subprocess.Popen:
    preexec = (lambda: os.sched_setaffinity(0, {cpu})) if cpu is not None else None
    return subprocess.Popen(
        _probe_command(kind, seconds), stdout=subprocess.PIPE, stderr=subprocess.PIPE, preexec_fn=preexec
    )


def _result(proc: subprocess.Popen, timeout_s: float) -> dict:
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise RuntimeError(f"host-check probe (pid {proc.pid}) did not finish in {timeout_s:.0f} s") from None
    if proc.returncode != 0:
        reason = err.decode(errors="replace").strip()
        raise RuntimeError(f"host-check probe failed (exit {proc.returncode}): {reason}")
    return json.loads(out)


def host_check(seconds: float = 5.0, cpus: list[int] | None = None, cpu_latency: str = "hold") -> dict:
    """Spin probes on ``cpus`` (default: every CPU this process may use) at once, then the timer probe.

    ``cpu_latency``: as ``hil run --cpu-latency`` (default ``hold``: the CPUs kept out of their idle
    halt while the probes run, as during a run), so the figures describe the host a run sees."""
    with CpuLatency(cpu_latency) as held:
        return {**_probes(seconds, cpus), "cpu_latency": held}


def _probes(seconds: float, cpus: list[int] | None) -> dict:
    cpus = sorted(os.sched_getaffinity(0)) if cpus is None else list(cpus)
    # CLK_TCK: steal is counted in clock ticks
    tick_s = 1.0 / os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 0.01
    steal_before = cpu_steal_ticks()
    procs = {cpu: _run_probe("spin", seconds, cpu) for cpu in cpus}
    limit = seconds + 30.0  # start-up of a probe on a busy host; nothing runs unbounded
    spin = {str(cpu): _result(proc, limit) for cpu, proc in procs.items()}
    steal_after = cpu_steal_ticks()
    timer = _result(_run_probe("timer", seconds, cpus[0] if cpus else None), limit)
    longest = max([s["longest_ms"] for s in spin.values()] + [(timer["lateness_us"]["max"] or 0) / 1e3])
    steal = None
    if steal_before is not None and steal_after is not None:
        steal = (steal_after - steal_before) * tick_s / (seconds * max(1, len(cpus)))
    return {
        "seconds": seconds,
        "cpus": cpus,
        "spin": spin,
        "timer": timer,
        "steal_fraction": steal,
        "longest_stall_ms": longest,
        "stall_ms": STALL_MS,
        "fit_for_1khz": longest < STALL_MS,
    }


def describe(result: dict) -> str:
    """A few lines for a person: per CPU, the timer, the verdict."""
    lines = [f"host check: {result['seconds']:g} s on CPUs {result['cpus']}"]
    if result.get("cpu_latency"):
        lines.append(f"  {describe_cpu_latency(result['cpu_latency'])}")
    for cpu, s in result["spin"].items():
        lines.append(
            f"  CPU {cpu}: {s['gaps_over_1ms']} stalls over 1 ms, {s['gaps_over_10ms']} over 10 ms, "
            f"longest {s['longest_ms']:.1f} ms, {100 * s['lost_fraction']:.2f} % of the time lost"
        )
    t = result["timer"]["lateness_us"]
    lines.append(
        f"  1 ms timer: late p50 {t['p50']:.0f} us, p99 {t['p99']:.0f} us, max {t['max'] / 1e3:.1f} ms"
    )
    if result["steal_fraction"] is not None:
        lines.append(f"  steal time: {100 * result['steal_fraction']:.2f} % of the CPUs")
    verdict = "fit" if result["fit_for_1khz"] else "NOT fit"
    lines.append(
        f"  {verdict} for a 1 kHz loop: the longest stall was {result['longest_stall_ms']:.1f} ms "
        f"(a stall of {result['stall_ms']:g} ms can cost the bound, docs/latency.md)"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``hil host-check [--seconds S] [--json]``: the host check, described or as JSON.

    ``--probe spin|timer`` runs one probe alone and prints its JSON (the check starts one such
    process per probe)."""
    from hil.realtime.options import Parser  # a usage error in one line, exit 2

    p = Parser(
        prog="hil host-check",
        description="how much this machine stalls a 1 kHz loop, before any bench runs (cyclictest-like)",
    )
    p.add_argument("--seconds", type=float, default=5.0, help="length of each probe (default 5 s)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.add_argument(
        "--cpu-latency",
        choices=("hold", "off"),
        default="hold",
        help="hold = the CPUs kept out of their idle halt while probing, as `hil run` does "
        "(default); off = not",
    )
    p.add_argument("--probe", choices=("spin", "timer"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if not 0.05 <= args.seconds <= 600:
        print("error: --seconds must be between 0.05 and 600", file=sys.stderr)
        return 2
    if args.probe is not None:
        print(f"probing: {args.probe}", file=sys.stderr, flush=True)  # the loop starts now (for a test)
        result = spin_probe(args.seconds) if args.probe == "spin" else timer_probe(args.seconds)
        print(json.dumps(result))
        return 0
    result = host_check(args.seconds, cpu_latency=args.cpu_latency)
    print(json.dumps(result, indent=2) if args.json else describe(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
