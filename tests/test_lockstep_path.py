"""Lockstep's schedule and the shared per-step path, made cheaper without dropping a check.

- lockstep puts the plant, the controller and the bridge on one CPU (the recorder on the others)
  and blocks; real time keeps the plant alone on its CPU;
- ``--poll spin`` polls a bounded time, then sleeps: a datagram that arrives during the spin or
  after it is seen, a silent socket times out;
- the decoded payload is a writable copy of its own (not a view of the datagram), and every
  non-finite value in every position is still refused;
- the row log writes each part into its columns, and refuses a part of the wrong size;
- the noise drawn a block at a time is the stream drawn one row per sample interval;
- a reference sampled into the caller's buffer equals its own sample.
"""

from __future__ import annotations

import os
import socket
import threading
import time

import numpy as np
import pytest

from hil.bench.launcher import cpu_plan
from hil.core.disturbances import AHEAD, WhiteNoiseTorque
from hil.core.references import ChirpReference, TrackingDifferentiatorStep
from hil.io.protocol import FIELDS, MessageType, ProtocolError, decode, encode
from hil.realtime.node import RowLog
from hil.realtime.transport import Endpoint


def test_lockstep_shares_one_cpu_and_real_time_keeps_the_plant_alone(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2})
    lockstep = cpu_plan(True, "lockstep")
    assert lockstep["plant"] == lockstep["controller"] == lockstep["bridge"] == {0}
    assert lockstep["recorder"] == {1, 2}
    realtime = cpu_plan(True, "realtime")
    assert realtime["plant"] == {0} and realtime["controller"] == realtime["bridge"] == {1, 2}
    assert cpu_plan(True, "lockstep", plan="split") == realtime
    assert cpu_plan(False, "lockstep") == {}
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {3})
    assert cpu_plan(True, "lockstep") == {}  # one CPU: nothing to place


def test_spin_then_block_sees_a_datagram_during_and_after_the_spin_and_times_out_on_silence():
    endpoint = Endpoint(("127.0.0.1", 0), "spin", spin_s=50e-6)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        start = time.monotonic()
        assert not endpoint.wait_readable(0.02)  # silence: the whole timeout, then False
        assert time.monotonic() - start >= 0.019
        sender.sendto(b"now", endpoint.address)
        time.sleep(0.01)
        assert endpoint.wait_readable(0.5)  # already there: seen by the first poll
        assert endpoint.sock.recv(64) == b"now"
        later = threading.Timer(0.05, lambda: sender.sendto(b"late", endpoint.address))
        later.start()
        start = time.monotonic()
        assert endpoint.wait_readable(2.0)  # long after the 50 us spin: the select sees it
        assert time.monotonic() - start < 1.5
        later.join()
        assert endpoint.sock.recv(64) == b"late"
    finally:
        sender.close()
        endpoint.close()


@pytest.mark.parametrize("kind", [MessageType.STATE, MessageType.DELIVERED, MessageType.TIMING])
def test_every_nonfinite_value_in_every_position_is_refused_and_values_are_a_copy(kind):
    rows = len(FIELDS[kind])
    good = np.arange(rows * 3, dtype=float).reshape(rows, 3) * 1e300  # huge but finite: taken
    data = encode(kind, 1, 2, 3, values=good)
    message = decode(data)
    assert np.array_equal(message.values, good) and message.values.flags.writeable
    message.values[0, 0] = 1.0  # the message's own memory: the datagram is untouched
    assert np.array_equal(decode(data).values, good)
    for i in range(rows * 3):
        for bad in (np.nan, np.inf, -np.inf):
            values = good.copy()
            values.flat[i] = bad
            with pytest.raises(ProtocolError) as refused:
                decode(encode(kind, 1, 2, 3, values=values))
            assert refused.value.reason == "nonfinite"


def test_the_row_log_writes_each_part_into_its_columns_and_refuses_a_wrong_size(tmp_path):
    log = RowLog(tmp_path / ".rows", [("step", 1), ("vector", 3), ("block", 6), ("flag", 1)])
    log.append(7, np.array([1.0, 2.0, 3.0]), np.arange(6.0).reshape(2, 3), True)
    log.append(8, (4.0, 5.0, 6.0), np.ones((3, 2)), np.float64(0.0))
    for wrong in ((9, np.zeros(2), np.zeros(6), 0), (9, np.zeros(3), np.zeros(5), 0), (9, np.zeros(3))):
        with pytest.raises(ValueError):
            log.append(*wrong)
    rows = log.read()
    assert rows["step"][:2].tolist() == [7.0, 8.0]
    assert rows["vector"][:2].tolist() == [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
    assert (
        rows["block"][0].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0] and rows["block"][1].tolist() == [1.0] * 6
    )
    assert rows["flag"][:2].tolist() == [1.0, 0.0]


def test_noise_drawn_a_block_at_a_time_is_the_stream_drawn_one_row_per_interval():
    h, hold, steps = 1e-3, 2e-3, 3 * AHEAD + 17  # past several blocks
    noise = WhiteNoiseTorque(0.3, hold, 11, [1.0, 0.0, 1.0])
    scalar = np.array([noise.sample(k * h).copy() for k in range(steps)])
    rng = np.random.default_rng(11)
    mask = np.array([1.0, 0.0, 1.0])
    rows = [0.3 * rng.standard_normal((1, 3)) * mask for _ in range((steps - 1) // 2 + 1)]
    expected = np.array([rows[int(np.floor(k * h / hold + 1e-9))][0] for k in range(steps)])
    assert np.array_equal(scalar, expected)
    noise.reset()  # the batch path over the same stream, mixed with the scalar one
    mixed = np.concatenate(
        [noise.samples(np.arange(1500) * h), [noise.sample(k * h) for k in range(1500, steps)]]
    )
    assert np.array_equal(mixed, expected)


@pytest.mark.parametrize(
    "make",
    [
        lambda: TrackingDifferentiatorStep(0.2, 1e-3, np.array([1.0, 1.0, 0.0]), start_s=0.05),
        lambda: ChirpReference(0.1, 0.2, 1.0, 4.0, 2.0, [0.0, 1.0, 0.0]),
    ],
)
def test_a_reference_sampled_into_a_buffer_equals_its_own_sample(make):
    a, b = make(), make()
    out = np.empty((3, 3))
    for k in range(300):
        t = k * 1e-3
        sample = a.sample(t)
        assert b.sample_into(t, out) is out
        assert np.array_equal(out, np.array([sample.attitude, sample.rate, sample.acceleration]))
    assert not np.shares_memory(a.sample(0.3).attitude, a.sample(0.301).attitude)  # a sample is its own


def test_lockstep_gives_the_recorder_on_its_own_cpus_normal_priority(monkeypatch, tmp_path):
    from hil.bench.launcher import _command
    from hil.bench.options import BenchOptions

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    ports = {
        name: 40000 + i for i, name in enumerate(("plant", "controller", "bridge", "recorder", "launcher"))
    }

    def nice(mode: str) -> list[str]:
        words = _command("recorder", BenchOptions(mode=mode, out=str(tmp_path)), ports, tmp_path)
        return words[words.index("--nice") : words.index("--nice") + 2] if "--nice" in words else []

    assert nice("lockstep") == ["--nice", "0"]
    assert nice("realtime") == []  # the default, 10: in real time it shares a CPU with the loop


def test_the_lockstep_schedule_option_places_and_waits_as_it_says(monkeypatch, tmp_path):
    """hil run --lockstep-schedule: shared (the default) blocks on one CPU; split polls with
    sched_yield on the real-time plan, where the recorder shares the others' CPU (no --nice 0)."""
    from hil.bench.launcher import _command
    from hil.bench.options import BenchOptions

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    ports = {
        name: 40000 + i for i, name in enumerate(("plant", "controller", "bridge", "recorder", "launcher"))
    }

    def words(name: str, schedule: str) -> list[str]:
        options = BenchOptions(mode="lockstep", lockstep_schedule=schedule, out=str(tmp_path))
        return _command(name, options, ports, tmp_path)

    for name in ("plant", "controller", "bridge"):
        assert words(name, "shared")[words(name, "shared").index("--poll") + 1] == "block"
        assert words(name, "split")[words(name, "split").index("--poll") + 1] == "busy"
    assert "--nice" in words("recorder", "shared") and "--nice" not in words("recorder", "split")
