"""The netem proxy's release schedule, through a real proxy process with real UDP on loopback.

- every datagram is released exactly once, in the order of its release time, never before it:
  from the proxy's own per-datagram records and from the receiver's clock, for several schedules;
- the release error is measured per datagram and reported; it is judged against `hil host-check`
  figures taken in the same test (skipped with them when the host cannot keep a 1 kHz timer);
- a flood neither starves the releases (reads between two looks at the heap are bounded) nor takes
  the proxy's CPU (the intake is bounded by its rate), and the proxy still forwards afterwards;
- a bad ``--release`` is refused in one line, exit 2; a refused SCHED_FIFO is reported, not fatal.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil.bench.options import free_ports
from hil.realtime.timing import STALL_MS
from host_check.check import host_check
from netem_proxy import proxy as proxy_module
from netem_proxy.proxy import DEFAULT_RELEASE, LATE_US, READ_BUDGET, READ_BURST, READ_RATE, main
from netem_proxy.release import ReleaseSchedule, Waiter, parse_schedule

HEADER = struct.Struct("<Iq")  # sequence number, send time (monotonic ns)


class Proxy:
    """A ``hil netem`` process between the test's sender and its receiver socket."""

    def __init__(self, tmp: Path, spec: str, release: str = DEFAULT_RELEASE) -> None:
        self.receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.receiver.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.receiver.bind(("127.0.0.1", 0))
        self.port = free_ports(1)[0]
        self.report_path, self.records_path = tmp / "netem.json", tmp / "netem.npy"
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "netem_proxy.proxy",
                "--listen",
                f"127.0.0.1:{self.port}",
                "--forward",
                f"127.0.0.1:{self.receiver.getsockname()[1]}",
                "--release",
                release,
                "--report",
                str(self.report_path),
                "--records",
                str(self.records_path),
                "--duration",
                "60",  # bounded even if the test dies
                *spec.split(),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        line = self.proc.stdout.readline()
        assert line.startswith("READY netem"), (line, self.proc.stderr.read())

    def send_paced(self, n: int, rate: float = 1000.0) -> np.ndarray:
        """``n`` datagrams at ``rate`` (sleeping to an absolute schedule); their send times (ns)."""
        sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sent = np.empty(n, dtype=np.int64)
        start = time.monotonic()
        for k in range(n):
            remaining = start + k / rate - time.monotonic()
            if remaining > 0:
                time.sleep(remaining)
            sent[k] = time.monotonic_ns()
            sender.sendto(HEADER.pack(k, sent[k]), ("127.0.0.1", self.port))
        sender.close()
        return sent

    def receive(self, n: int, patience_s: float = 10.0, extra_s: float = 0.3) -> list[tuple[int, int]]:
        """(sequence number, arrival ns) of the test's datagrams, in arrival order: until ``n`` came
        or none came for ``patience_s`` (a host stall is not a loss), then any extra copy that comes
        within ``extra_s``."""
        got = []
        self.receiver.settimeout(patience_s)
        while len(got) < 2 * n:
            if len(got) == n:
                self.receiver.settimeout(extra_s)
            try:
                data = self.receiver.recv(256)
            except TimeoutError:
                break
            if len(data) == HEADER.size:
                got.append((HEADER.unpack(data)[0], time.monotonic_ns()))
        return got

    def finish(self) -> tuple[dict, np.ndarray]:
        self.proc.terminate()
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
        self.receiver.close()
        return json.loads(self.report_path.read_text()), np.load(self.records_path)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)


def _check_releases(
    report: dict, records: np.ndarray, got: list[tuple[int, int]], sent: np.ndarray, delay_s: tuple
) -> None:
    """Exactly once, in order of release time, never early: by the proxy's records and by the
    receiver; each datagram's delay within ``delay_s`` (low, high)."""
    n = sent.size
    forward = report["forward"]
    release = report["release"]
    assert forward["packets"] == n and forward["lost"] == 0 and forward["limit_drops"] == 0
    assert release["released"] == release["recorded"] == records.shape[0] == n
    arrived, due, error_us = records[:, 0], records[:, 1], records[:, 2]
    number = records[:, 3].astype(int)
    assert sorted(number) == list(range(1, n + 1))  # each arrival released once
    assert np.all(np.diff(due) >= 0)  # in the order of release time
    assert np.all(error_us >= 0)  # never before it
    low, high = delay_s
    assert np.all(due - arrived >= low - 1e-9) and np.all(due - arrived <= high + 1e-9)  # the spec's delays
    # the receiver: each datagram once, in the proxy's release order (sequence k arrived k + 1-th)
    assert [k for k, _ in got] == list(number - 1)
    # and, by its own clock (the same CLOCK_MONOTONIC), never before its release time, nor the
    # release time before the datagram's arrival at the proxy, nor that before its send time
    by_number = np.argsort(number)
    receiver_ns = np.array([t for _, t in sorted(got)], dtype=float)
    assert np.all(receiver_ns >= due[by_number] * 1e9 - 1.0)  # 1 ns: float seconds
    assert np.all(due >= arrived) and np.all(arrived[by_number] * 1e9 >= sent - 1.0)
    assert release["error_us"]["p99"] is not None and release["error_us"]["max"] >= release["error_us"]["p99"]
    assert release[f"late_over_{LATE_US:g}us"] == int(np.count_nonzero(error_us > LATE_US))


@pytest.mark.parametrize("release", [DEFAULT_RELEASE, "select,spin=0", "timerfd,spin=50", "select,spin=500"])
def test_every_datagram_is_released_once_in_order_of_release_time_and_never_early(tmp_path, release):
    """A delay with a jitter wider than the spacing, so the release order differs from the arrival
    order: the heap must reorder them by release time."""
    proxy = Proxy(tmp_path, "delay 5ms 3ms", release)
    try:
        n = 400
        sent = proxy.send_paced(n)
        got = proxy.receive(n)
        report, records = proxy.finish()
    finally:
        proxy.kill()
    assert report["release"]["schedule"] == parse_schedule(release).name
    assert list(records[:, 3]) != sorted(records[:, 3])  # the jitter did reorder
    _check_releases(report, records, got, sent, (0.002, 0.008))


def _host_figures(host: dict) -> str:
    t = host["timer"]["lateness_us"]
    stall = host["longest_stall_ms"]
    return f"longest stall {stall:.1f} ms, 1 ms timer late p50 {t['p50']:.0f} us p99 {t['p99']:.0f} us"


def test_release_error_is_judged_against_the_hosts_own_timer(tmp_path):
    """The default schedule at 1 kHz adds at most 200 us to the p99 lateness the host gives a plain
    1 ms timer, measured before and after by `hil host-check`; skipped when the host stalls."""
    before = host_check(1.0)
    proxy = Proxy(tmp_path, "delay 2ms")
    try:
        sent = proxy.send_paced(2000)
        got = proxy.receive(2000)
        report, records = proxy.finish()
    finally:
        proxy.kill()
    after = host_check(1.0)
    _check_releases(report, records, got, sent, (0.002, 0.002))
    p99 = report["release"]["error_us"]["p99"]
    worst = max((before, after), key=lambda h: h["timer"]["lateness_us"]["p99"])
    figures = f"release error p99 {p99:.0f} us; host: {_host_figures(before)}; after: {_host_figures(after)}"
    if max(before["longest_stall_ms"], after["longest_stall_ms"]) >= STALL_MS:
        pytest.skip(f"the host stalled: {figures}")
    assert p99 <= LATE_US + worst["timer"]["lateness_us"]["p99"], figures


def _flood(port: int, seconds: float) -> None:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for _ in range(200):
            sock.sendto(b"flood!!!", ("127.0.0.1", port))


def test_a_flood_neither_starves_the_releases_nor_takes_the_cpu(tmp_path):
    proxy = Proxy(tmp_path, "delay 2ms")
    flooder = multiprocessing.get_context("spawn").Process(target=_flood, args=(proxy.port, 1.5))
    try:
        flooder.start()
        time.sleep(0.5)  # the flood is on
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        flooder.join(30)
        time.sleep(0.2)
        # afterwards the proxy forwards again at once: the flood locked nobody out
        proxy.receiver.settimeout(0.01)
        try:
            while True:
                proxy.receiver.recv(256)
        except TimeoutError:
            pass
        probe.sendto(HEADER.pack(7, time.monotonic_ns()), ("127.0.0.1", proxy.port))
        proxy.receiver.settimeout(5.0)
        while len(data := proxy.receiver.recv(256)) != HEADER.size:
            pass
        assert HEADER.unpack(data)[0] == 7
        report, records = proxy.finish()
    finally:
        proxy.kill()
        if flooder.is_alive():
            flooder.kill()
    release, forward = report["release"], report["forward"]
    # the reads between two looks at the release heap: one budget per socket at most
    assert 0 < release["most_reads_between_releases"] <= 2 * READ_BUDGET
    # the intake: at most the bucket plus the rate over the proxy's run
    assert forward["packets"] <= READ_BURST + READ_RATE * release["wall_s"] + 1
    assert np.all(records[:, 2] >= 0) and np.all(np.diff(records[:, 1]) >= 0)
    assert release["released"] == forward["delivered"]  # all that was queued went out
    if release["intake_pauses"] == 0:  # the flood was slower than the intake: the bound never acted
        rate = forward["packets"] / release["wall_s"]
        pytest.skip(
            f"the flood reached only {rate:.0f} datagrams/s, below the intake bound {READ_RATE:.0f}/s"
        )


def test_bad_release_schedules_are_refused_in_one_line(capsys):
    for text, reason in (
        ("sleep", "first word must be select or timerfd"),
        ("timerfd,spin=-3", "out of range"),
        ("timerfd,fifo=200", "out of range"),
        ("select,warp=9", "unknown 'warp=9'"),
    ):
        with pytest.raises(ValueError, match=reason):
            parse_schedule(text)
    assert main(["--listen", "127.0.0.1:0", "--forward", "127.0.0.1:9", "--release", "sleep"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "--release" in err and "select or timerfd" in err
    assert parse_schedule("timerfd,busy").spin_s == float("inf")
    assert parse_schedule("select,spin=20,slack=1,fifo=5") == ReleaseSchedule("select", 20e-6, 1, 5)


def test_a_refused_real_time_priority_is_reported_and_not_fatal(monkeypatch):
    def refuse(*_):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    waiter = Waiter(parse_schedule("timerfd,spin=50,fifo=10"), [])
    try:
        reason = waiter.apply()
    finally:
        waiter.close()
    assert reason is not None and "SCHED_FIFO 10 refused" in reason and "CAP_SYS_NICE" in reason
    assert proxy_module.DEFAULT_RELEASE == DEFAULT_RELEASE


def test_the_release_sweep_benchmark_measures_each_setting_and_picks_by_its_figures():
    """bench/bench_netem.py --case release-sweep, short: two schedules and one placement of a loop
    stand-in, one round. Each leg releases every datagram once and never early; its CPU share is
    a share of the stream's wall time; the pick is the cheapest schedule that meets 200 us within
    the CPU budget, or none when none does."""
    import argparse
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "bench_netem", Path(__file__).resolve().parents[1] / "bench" / "bench_netem.py"
    )
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    schedules = [DEFAULT_RELEASE, "timerfd,spin=0"]
    swept = [DEFAULT_RELEASE, f"{DEFAULT_RELEASE}@idle", "timerfd,spin=0", "timerfd,spin=0@idle"]
    args = argparse.Namespace(
        cpu_latency=["hold", "off"],
        rate=1000.0,
        seconds=0.4,
        rounds=1,
        spec="delay 5ms",
        schedules=schedules,
        placement=[DEFAULT_RELEASE],
        default=DEFAULT_RELEASE,
        cpu_budget=0.20,
        host_seconds=0.2,
    )
    out = bench.release_sweep(args)
    summary = out["summary"]
    assert set(summary) == {*swept, *(f"{DEFAULT_RELEASE} ({v})" for v in bench.PLACEMENTS)}
    for name, figures in summary.items():
        (leg,) = figures["rounds"]
        assert leg["released_before_time"] == 0, name
        assert 0 <= leg["p50_us"] <= leg["p99_us"] <= leg["p999_us"], name
        assert 0.0 < leg["cpu_fraction"] < 1.1, name  # a single-threaded proxy: at most its CPU
        assert figures["p99_us"]["median"] == leg["p99_us"]
    meets = [
        s
        for s in swept
        if summary[s]["p99_us"]["median"] <= 200.0 and summary[s]["cpu_fraction"]["median"] <= 0.20
    ]
    pick = out["cheapest_meeting_200us"]
    if meets:
        assert pick in meets
        assert all(
            summary[pick]["cpu_fraction"]["median"] <= summary[s]["cpu_fraction"]["median"] for s in meets
        )
    else:
        assert pick is None
    assert out["targets"]["release_error_p99_le_200us"]["met"] == (DEFAULT_RELEASE in meets)
