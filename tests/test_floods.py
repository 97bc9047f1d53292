"""Bounded memory and time under floods: junk from many source ports, and valid-looking datagrams
at the sender's maximum rate, at a real plant process over UDP on 127.0.0.1.

The short versions run in CI; ``bench/bench_floods.py`` runs the full-size targets (1,000,000
source ports; 100,000 datagrams at maximum rate against a clean run of the whole bench).
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from host_load import EXIT_S

from hil.io.protocol import FIELDS, ControlCode, MessageType, decode, encode
from hil.realtime.transport import BURST, RATE_TABLE_SIZE, STRANGER_BURST, Endpoint


def rss_mb(pid: int) -> float:
    """Resident memory of a process (MB), from /proc."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmRSS for {pid}")


def kernel_drops(port: int) -> int:
    """The datagrams the kernel dropped at the 127.0.0.1 UDP socket on ``port`` because it was full
    (the ``drops`` column of /proc/net/udp)."""
    local = f"0100007F:{port:04X}"
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        fields = line.split()
        if fields[1] == local:
            return int(fields[-1])
    raise AssertionError(f"no UDP socket on 127.0.0.1:{port}")


def junk_from_ports(target: tuple[str, int], ports: range, batch: int = 500) -> int:
    """One junk datagram from each port of ``ports`` (bound on 127.0.0.1; ports in use are skipped),
    ``batch`` sockets open at a time. Returns how many were sent."""
    rng = np.random.default_rng(1)
    junk = rng.bytes(156)
    sent = 0
    start = ports.start
    while start < ports.stop:
        socks = []
        for port in range(start, min(start + batch, ports.stop)):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                s.close()
                continue
            socks.append(s)
        for s in socks:
            try:
                s.sendto(junk, target)
                sent += 1
            except OSError:
                pass
            s.close()
        start += batch
    return sent


def valid_looking(n: int, seed: int = 2) -> list[bytes]:
    """``n`` DELIVERED datagrams with a valid CRC, for steps the plant has not reached, with random
    sequence numbers: everything a receiver must decode before it can refuse them."""
    rng = np.random.default_rng(seed)
    values = np.zeros((len(FIELDS[MessageType.DELIVERED]), 3))
    return [
        encode(MessageType.DELIVERED, int(rng.integers(1 << 32)), 10**6 + i, 0, values=values)
        for i in range(n)
    ]


def flood(target: tuple[str, int], datagrams: list[bytes], total: int, sources: int = 64) -> float:
    """Send ``total`` datagrams (cycling ``datagrams``) as fast as this process can, round robin from
    ``sources`` local sockets (so the per-source rate limit lets most reach the decoder). Returns the
    seconds it took."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(sources)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    start = time.monotonic()
    n = len(datagrams)
    for i in range(total):
        try:
            socks[i % sources].sendto(datagrams[i % n], target)
        except OSError:
            pass  # a full socket buffer: the datagram is the kernel's to drop
    took = time.monotonic() - start
    for s in socks:
        s.close()
    return took


def test_the_rate_limit_table_stays_bounded_and_still_limits():
    """White box: sources that are not peers share one bucket (STRANGER_BURST at once), the table of
    per-source buckets never holds more than RATE_TABLE_SIZE, one source over its burst is limited,
    and a peer (a source whose datagram was used) never is."""
    endpoint = Endpoint(("127.0.0.1", 0), "t")
    try:
        allowed = [endpoint._allowed(("127.0.0.1", port)) for port in range(5000)]
        passed = allowed.count(True)  # the burst, and what the bucket refilled meanwhile
        assert STRANGER_BURST <= passed < STRANGER_BURST + 1000 and endpoint.rate_limited == 5000 - passed
        assert len(endpoint._buckets) == RATE_TABLE_SIZE
        endpoint.rate_limited = 0
        endpoint._strangers = (1e12, time.monotonic())  # only the source's own bucket now
        endpoint.rate_limit_pps = 1.0  # so that it does not refill while the test runs
        source = ("127.0.0.1", 60001)
        results = [endpoint._allowed(source) for _ in range(int(BURST) + 500)]
        assert results.count(False) >= 490 and endpoint.rate_limited == results.count(False)
        link = endpoint.link("delivered")
        data = encode(
            MessageType.DELIVERED, 0, 0, 0, values=np.zeros((len(FIELDS[MessageType.DELIVERED]), 3))
        )
        link.use(link.accept(data, {MessageType.DELIVERED}, source))
        assert all(endpoint._allowed(source) for _ in range(10_000))
    finally:
        endpoint.close()


def _plant(tmp_path: Path, controller: socket.socket, *args: str) -> tuple[subprocess.Popen, tuple[str, int]]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "plant_server.server", "--scenario", "demo_realtime", "--autostart",
         "--poll", "block", "--bind", "127.0.0.1:0", "--controller",
         f"127.0.0.1:{controller.getsockname()[1]}", "--notify", "--out", str(tmp_path), *args],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    line = proc.stdout.readline() if proc.stdout else ""
    assert line.startswith("READY"), line
    host, port = line.split()[2].rsplit(":", 1)
    return proc, (host, int(port))


@pytest.mark.bench
def test_junk_from_20000_source_ports_costs_the_plant_no_memory(tmp_path):
    """A running plant gets one junk datagram from each of 20,000 distinct local ports: its resident
    memory grows by less than 2 MB (the old rate-limit table grew by 22 MB per 64,000 ports), and
    every datagram is counted (rejected, nothing rate-limited: one each)."""
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    proc, plant = _plant(  # no bridge answers: a long watchdog, so no failsafe fails the run
        tmp_path, sink, "--rate", "200", "--timer", "sleep", "--duration", "600", "--watchdog-ms", "60000"
    )
    try:
        time.sleep(1.0)
        before = rss_mb(proc.pid)
        sent = junk_from_ports(plant, range(20000, 40000))
        time.sleep(0.5)
        grown = rss_mb(proc.pid) - before
        dropped = kernel_drops(plant[1])  # before the socket closes with the plant
        controller = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        controller.sendto(encode(MessageType.CONTROL, 0, 0, 0, code=ControlCode.STOP), plant)
        controller.close()
        assert proc.wait(timeout=EXIT_S) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(EXIT_S)
        sink.close()
    assert sent >= 19000
    report = json.loads((tmp_path / "plant.json").read_text())
    link = report["links"]["delivered"]
    # every datagram is accounted for: read and counted by the plant, or dropped by the kernel
    # when the plant's socket was full (a loaded host reads it late; /proc/net/udp counts those)
    read = link["rejected"] + report["rate_limited"]
    assert read + dropped >= sent, (read, dropped, sent)
    assert grown < 2.0, f"the plant grew by {grown:.1f} MB"
    # 10,000 sources read would have grown the old table by 3.4 MB, over the 2 MB: still decisive
    if read < sent / 2:
        pytest.skip(f"the host let the plant read {read} of {sent} datagrams (the kernel dropped {dropped})")


@pytest.mark.bench
def test_valid_looking_datagrams_at_maximum_rate_never_take_a_deadline(tmp_path):
    """A real-time plant at 100 Hz; 150,000 valid-looking DELIVERED (CRC-valid, steps not yet sent)
    from 64 local ports at this process's maximum rate. The old plant read the socket until it was
    empty, so every step of the flood started late by about the flood's length (0.25-0.45 s for a
    0.3 s burst). Now a read never runs past a deadline: the median lateness of the steps due during
    the flood stays a small fraction of it (the median, so a host stall of a few steps does not
    decide the test), no flood datagram is taken, and each is counted."""
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    sink.bind(("127.0.0.1", 0))
    sink.settimeout(5.0)
    proc, plant = _plant(tmp_path, sink, "--rate", "100", "--duration", "600", "--watchdog-ms", "60000")
    datagrams = valid_looking(2000)
    try:
        decode(sink.recvfrom(4096)[0], {MessageType.STATE})  # running
        time.sleep(0.3)
        flood_start = time.time_ns()
        took = flood(plant, datagrams, 150_000)
        flood_end = time.time_ns()
        time.sleep(0.3)
        stopper = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        stopper.sendto(encode(MessageType.CONTROL, 0, 0, 0, code=ControlCode.STOP), plant)
        stopper.close()
        assert proc.wait(timeout=60) == 0
        sends = {}
        sink.settimeout(0.1)
        while True:
            try:
                state = decode(sink.recvfrom(4096)[0], {MessageType.STATE})
            except TimeoutError:
                break
            sends[state.step] = state.send_time_ns
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(EXIT_S)
        sink.close()
    rows = np.load(tmp_path / "plant.npz")
    lateness = rows["lateness_ns"]
    # the steps due during the flood: their deadline is their STATE's send time less their lateness
    during = [
        k for k, t in sends.items() if k < len(lateness) and flood_start <= t - lateness[k] <= flood_end
    ]
    assert took > 0.2 and len(during) >= 10, (took, len(during))
    median_ms = float(np.median(lateness[during])) / 1e6
    assert median_ms < 0.25 * took * 1e3, f"median lateness {median_ms:.1f} ms in a {took:.2f} s flood"
    assert np.abs(rows["applied"]).max() == 0.0  # no flood datagram was taken
    report = json.loads((tmp_path / "plant.json").read_text())
    link = report["links"]["delivered"]
    assert link["received"] == 0 and link["rejected_by_reason"]["unsent_step"] > 0
