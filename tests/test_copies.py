"""The recorder's copies, batched: a batch splits into exactly the datagrams sent, in order; an
endpoint sends one when it is full, when its oldest copy is old, and when it closes; a real
recorder records each datagram of a batch as it would a single one, and drops a malformed batch
whole, counted by reason; a real lockstep run records every datagram through batches; the
recorder's protobuf messages (to_proto) are the ones built field by field."""

from __future__ import annotations

import json
import socket
import struct
import subprocess
import sys
import time

import numpy as np
import pytest
from host_load import EXIT_S
from mcap.reader import make_reader

from hil.bench.launcher import run_bench
from hil.bench.options import BenchOptions, free_ports
from hil.io.copies import (
    BATCH_AGE_NS,
    BATCH_BYTES,
    BATCH_HEADER,
    BATCH_MAGIC,
    BATCH_REJECTS,
    BATCH_VERSION,
    LENGTH,
    CopyBatch,
    MalformedBatch,
    split,
)
from hil.io.protocol import FIELDS, HEADER_SIZE, ControlCode, MessageType, encode, payload
from hil.io.telemetry import CLASSES, NAMES, from_proto, to_proto
from hil.realtime.transport import Endpoint

LOOPBACK = ("127.0.0.1", 0)
SENT_NS = time.time_ns()  # the send time of the test's datagrams (one each, so they can be compared)


def _state(step: int) -> np.ndarray:
    return payload(MessageType.STATE, attitude=[0.01 * step, 0.0, 0.3], attitude_rate=0.0, body_rate=0.0,
                   substage_attitude=0.0, position=[0.0, 0.0, -800.0], velocity=0.0, disturbance=0.0,
                   applied_torque=0.0)  # fmt: skip


def _datagram(seq: int) -> bytes:
    return encode(
        MessageType.STATE, seq, seq, seq * 1_000_000, values=_state(seq), send_time_ns=SENT_NS + seq
    )


def _batch(datagrams: list[bytes], count: int | None = None, version: int = BATCH_VERSION) -> bytes:
    body = b"".join(LENGTH.pack(len(d)) + d for d in datagrams)
    return BATCH_HEADER.pack(BATCH_MAGIC, version, 0, len(datagrams) if count is None else count) + body


def _first_received(receiver: Endpoint) -> list[bytes]:
    """What ``receiver.receive_all`` hands over in the first read that hands over anything (waiting
    up to EXIT_S for it)."""
    got: list[bytes] = []
    deadline = time.monotonic() + EXIT_S
    while not got and time.monotonic() < deadline:
        receiver.wait_readable(0.1)
        receiver.receive_all(lambda d, _source: got.append(d))
    return got


def _receive(sock: socket.socket, timeout_s: float = 0.2) -> list[bytes]:
    """Every datagram waiting on ``sock`` (waiting up to ``timeout_s`` for each)."""
    sock.settimeout(timeout_s)
    out = []
    while True:
        try:
            out.append(sock.recv(1 << 16))
        except TimeoutError:
            return out


def test_a_batch_goes_out_when_the_next_datagram_would_not_fit():
    batches: list[bytes] = []
    batch = CopyBatch(lambda data: batches.append(bytes(data)))
    added = []
    while not batches:
        added.append(_datagram(len(added)))
        batch.add(added[-1], now_ns=0)  # none is old
    (full,) = batches
    assert len(full) <= BATCH_BYTES < len(full) + LENGTH.size + len(added[-1])  # one more would not fit
    assert split(full) == added[:-1]  # in the order added
    assert batch.count == 1  # the one that did not fit starts the next batch
    batch.flush()
    assert split(batches[1]) == added[-1:] and batch.count == 0
    batch.flush()  # nothing waiting: nothing sent
    assert len(batches) == 2


def test_a_batch_goes_out_when_its_oldest_datagram_is_old():
    batches: list[bytes] = []
    batch = CopyBatch(lambda data: batches.append(bytes(data)))
    x, y, z, w = (letter * HEADER_SIZE for letter in (b"x", b"y", b"z", b"w"))  # datagram-sized
    batch.add(x, now_ns=10)
    batch.add(y, now_ns=10 + BATCH_AGE_NS - 1)
    assert batches == []
    batch.add(z, now_ns=10 + BATCH_AGE_NS)
    assert [split(b) for b in batches] == [[x, y, z]]
    batch.add(w, now_ns=10 + 2 * BATCH_AGE_NS - 1)  # a new batch: its own oldest counts
    assert len(batches) == 1 and batch.count == 1


def test_a_datagram_too_large_for_a_batch_goes_alone_after_the_waiting_ones():
    sent: list[bytes] = []
    batch = CopyBatch(lambda data: sent.append(bytes(data)), limit=64)
    batch.add(b"a" * 40, now_ns=0)
    batch.add(b"b" * 100, now_ns=0)
    assert split(sent[0]) == [b"a" * 40] and sent[1] == b"b" * 100 and batch.count == 0


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b"PFHB\x01\x00", "batch_size"),
        (_batch([_datagram(0)], version=7), "batch_version"),
        (_batch([_datagram(0), _datagram(1)])[:-5], "batch_framing"),  # truncated: a length runs past the end
        (_batch([_datagram(0)]) + b"\x01", "batch_framing"),  # a length cut short
        (_batch([_datagram(0)], count=2), "batch_framing"),
        (_batch([_datagram(0), _datagram(1)], count=1), "batch_framing"),
    ],
)
def test_a_malformed_batch_gives_none_of_its_datagrams(data, reason):
    with pytest.raises(MalformedBatch) as caught:
        split(data)
    assert caught.value.reason == reason and reason in BATCH_REJECTS


def test_copies_leave_in_batches_when_full_when_old_and_at_close():
    """Real sockets: what reaches the recorder's socket, split, is byte for byte what the
    endpoint sent its peer, in order; each batch is one datagram of at most BATCH_BYTES; the
    last, partial one leaves at close."""
    recorder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    recorder.bind(LOOPBACK), peer.bind(LOOPBACK)
    sender = Endpoint(LOOPBACK, "test")
    sender.copy_to = recorder.getsockname()
    sender.copies.max_age_ns = 10**12  # by size and at close only (a busy host is slow)
    try:
        n = 100
        for k in range(n):
            sender.send("state", peer.getsockname(), MessageType.STATE, k, k * 1_000_000, values=_state(k))
        sender.send("control", peer.getsockname(), MessageType.CONTROL, 0, 0, code=ControlCode.STOP)
        sent = _receive(peer)
        assert len(sent) == n + 1
        before_close = _receive(recorder)
        # far fewer datagrams than copies (about 16 STATE a batch), each a full batch by size
        assert 0 < len(before_close) <= n // 10 and all(len(b) <= BATCH_BYTES for b in before_close)
        sender.close()
        batches = before_close + _receive(recorder)
        assert len(batches) == len(before_close) + 1  # the rest, at close
        copies = [d for b in batches for d in split(b)]
        assert copies == sent[:n]  # every copy once, in order; CONTROL is never copied
    finally:
        sender.close()
        recorder.close()
        peer.close()


def test_a_copy_waits_at_most_the_age_bound_behind_the_next():
    """The age bound: a copy added when the oldest in the batch is BATCH_AGE_NS old sends the
    batch at once, without waiting for it to fill or for close."""
    recorder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    recorder.bind(LOOPBACK)
    sender = Endpoint(LOOPBACK, "test")
    sender.copy_to = recorder.getsockname()
    try:
        sender.copy(_datagram(0))
        assert _receive(recorder, 0.02) == []  # young: it waits
        time.sleep(BATCH_AGE_NS / 1e9 * 1.2)
        sender.copy(_datagram(1))
        (batch,) = _receive(recorder)
        assert split(batch) == [_datagram(0), _datagram(1)]
        assert sender.copies.count == 0
        sender.flush()  # nothing waiting: nothing sent
        assert _receive(recorder, 0.02) == []
    finally:
        sender.close()
        recorder.close()


def test_a_full_batch_passes_whole_through_the_recorders_endpoint():
    """BATCH_BYTES fits one read of Endpoint.receive_all (the recorder's): a full batch arrives
    whole, not cut."""
    receiver = Endpoint(LOOPBACK, "recorder", rate_limit_pps=1e6)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sent: list[bytes] = []
        batch = CopyBatch(lambda data: sent.append(bytes(data)))
        filler = b"\x00" * 200
        while len(batch.buffer) + LENGTH.size + len(filler) <= BATCH_BYTES:
            batch.add(filler, 0)
        rest = BATCH_BYTES - len(batch.buffer) - LENGTH.size
        batch.add(b"\x01" * rest, 0)
        batch.flush()
        (data,) = sent
        assert len(data) == BATCH_BYTES
        sock.sendto(data, receiver.address)
        got = _first_received(receiver)
        assert got == [data] and split(got[0])[-1] == b"\x01" * rest
    finally:
        receiver.close()
        sock.close()


@pytest.mark.bench
@pytest.mark.timeout(120)
def test_a_real_recorder_records_batches_and_drops_malformed_ones_whole(tmp_path):
    """Good batches and single datagrams are recorded alike; each malformed batch is counted by its
    reason and none of its datagrams reaches the MCAP; a bad datagram inside a good batch is
    rejected alone, by the same checks as a single one."""
    (port,) = free_ports(1)
    mcap = tmp_path / "run.mcap"
    recorder = subprocess.Popen(
        [sys.executable, "-m", "recorder.recorder", "--bind", f"127.0.0.1:{port}", "--mcap", str(mcap),
         "--rerun", "off", "--exit-after-s", "20", "--no-idle", "--nice", "0", "--out", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=open(tmp_path / "recorder.stderr", "w"), text=True,
    )  # fmt: skip
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    address = ("127.0.0.1", port)
    corrupted = bytearray(_datagram(12))  # a value changed on the way: its CRC-32 no longer matches
    corrupted[40:48] = np.float64(np.nan).tobytes()
    damaged = bytearray(_datagram(13))
    damaged[0:4] = b"XXXX"
    sends = [
        _batch([_datagram(k) for k in range(0, 10)]),  # recorded: steps 0-9
        _datagram(10),  # a single datagram, as a process that does not batch sends it: step 10
        _batch([_datagram(11), bytes(corrupted), bytes(damaged), _datagram(14)]),  # 11 and 14
        _batch([_datagram(k) for k in range(20, 25)])[:-7],  # truncated: none of 20-24
        _batch([_datagram(k) for k in range(25, 28)], count=4),  # a wrong count: none of 25-27
        _batch([_datagram(28)], version=9),  # none
        b"PFHB",  # too short
        _batch([_datagram(k) for k in range(30, 33)]),  # recorded: 30-32
    ]
    try:
        assert recorder.stdout.readline().startswith("READY recorder"), (
            tmp_path / "recorder.stderr"
        ).read_text()
        for data in sends:
            sender.sendto(data, address)
            time.sleep(0.01)
        sender.sendto(encode(MessageType.CONTROL, 99, 0, 0, code=ControlCode.STOP), address)
        assert recorder.wait(EXIT_S) == 0, (tmp_path / "recorder.stderr").read_text()
    finally:
        sender.close()
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait()
    report = json.loads((tmp_path / "recorder.json").read_text())
    assert report["batches"] == {
        "received": 3,
        "datagrams": 17,  # 10 + 4 + 3: a single datagram is not a batch
        "rejected": {"batch_size": 1, "batch_version": 1, "batch_framing": 2},
        "rate_limited": 0,  # the sender's datagrams were used: a peer, never limited
    }
    assert report["rejected_by_reason"]["state"] == {"checksum": 1, "magic": 1}  # the type byte says STATE
    assert report["received"]["state"] == 16
    steps = {}
    with open(mcap, "rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=["/plant/state"]):
            proto = CLASSES["State"].FromString(message.data)
            steps[proto.step] = from_proto(MessageType.STATE, proto)
    assert sorted(steps) == [*range(0, 12), 14, 30, 31, 32]
    assert all(np.array_equal(values, _state(k)) for k, values in steps.items())  # value for value


@pytest.mark.bench
def test_a_lockstep_run_records_every_datagram_through_batches(tmp_path):
    """A real lockstep run with the recorder: every datagram each link sent, and every step's
    TIMING, is in the MCAP, carried by batches (the last ones sent at close)."""
    out = tmp_path / "run"
    summary = run_bench(
        BenchOptions(duration=0.5, mode="lockstep", out=str(out), rerun="off"), log=lambda *_: None
    )
    links, messages = summary["links"], summary["recording"]["messages"]
    assert messages["/plant/state"] == links["state"]["sent"] == summary["steps"] == 500
    assert messages["/controller/command"] == links["command"]["sent"]
    assert messages["/bridge/delivered"] == links["delivered"]["sent"]
    assert messages["/plant/timing"] == summary["steps"]
    batches = json.loads((out / "recorder.json").read_text())["batches"]
    data = sum(
        messages[t] for t in ("/plant/state", "/controller/command", "/bridge/delivered", "/plant/timing")
    )
    # a batch goes by age only when a copy is added to it, so each holds two copies at least, however
    # slow the host, but the last of each of the three processes (sent at close)
    assert batches["datagrams"] == data and batches["received"] <= data // 2 + 3
    assert not any(batches["rejected"].values())


def test_the_documented_batch_header_is_where_a_batch_has_it():
    """docs/protocol.md's batch table (generated by hil.io.protocol_doc) against a real batch."""
    from hil.io.protocol_doc import ROOT, TYPES

    sent: list[bytes] = []
    batch = CopyBatch(lambda data: sent.append(bytes(data)))
    for k in range(3):
        batch.add(_datagram(k), 0)
    batch.flush()
    section = (ROOT / "docs" / "protocol.md").read_text().split("## Batches to the recorder", 1)[1]
    rows = [line.strip("|").split("|") for line in section.splitlines() if line.startswith("| ")][1:5]
    codes = {name: code for code, name in TYPES.items()}
    fields = {}
    for offset, kind, name, _ in (map(str.strip, row) for row in rows):
        (fields[name],) = struct.unpack_from("<" + codes[kind], sent[0], int(offset))
    assert fields == {"magic": BATCH_MAGIC, "version": BATCH_VERSION, "reserved": 0, "count": 3}


def test_a_process_that_fails_still_sends_its_waiting_copies(tmp_path):
    """Node.run_guarded flushes the batches of its endpoints at any end: here a loop that raises
    before it closes its endpoint."""
    from hil.realtime.node import Node

    recorder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    recorder.bind(LOOPBACK)
    node = Node("test", str(tmp_path))
    endpoint = Endpoint(LOOPBACK, "test")
    endpoint.copy_to = recorder.getsockname()
    node.endpoints.append(endpoint)  # as node_endpoint does

    def main() -> int:
        endpoint.copy(_datagram(0))
        endpoint.copy(_datagram(1))
        raise RuntimeError("the loop failed")

    try:
        assert node.run_guarded(main) == 1  # EXIT_CRASH
        (batch,) = _receive(recorder)
        assert split(batch) == [_datagram(0), _datagram(1)]
    finally:
        endpoint.close()
        recorder.close()


def _proto_field_by_field(kind: MessageType, seq: int, step: int, sim_ns: int, send_ns: int, values):
    """The protobuf message built attribute by attribute: what to_proto's wire buffer must equal."""
    msg = CLASSES[NAMES[kind]](seq=seq, step=step, sim_time_ns=sim_ns, send_time_ns=send_ns)
    for name, (x, y, z) in zip(
        FIELDS[kind], np.asarray(values, dtype=float).reshape(-1, 3).tolist(), strict=True
    ):
        vec = getattr(msg, name)
        vec.x, vec.y, vec.z = x, y, z
    return msg


@pytest.mark.parametrize("kind", list(FIELDS))
def test_the_recorders_protobuf_messages_are_the_field_by_field_ones(kind):
    """to_proto (the vectors parsed from one preallocated wire buffer) against the message built
    field by field: equal messages, equal bytes, for random values, zeros, -0.0, the extremes."""
    rng = np.random.default_rng(int(kind))
    rows = len(FIELDS[kind])
    cases = [rng.normal(size=(rows, 3)) * 10.0 ** rng.integers(-300, 300) for _ in range(200)]
    cases += [np.zeros((rows, 3)), np.full((rows, 3), -0.0), np.full((rows, 3), 5e-324),
              np.full((rows, 3), -1.7976931348623157e308)]  # fmt: skip
    for case in cases[:50]:
        case[rng.integers(0, rows), rng.integers(0, 3)] = 0.0
        case[rng.integers(0, rows), rng.integers(0, 3)] = -0.0
    for i, values in enumerate(cases):
        header = (i * 7919 % 2**32, i, (-1) ** i * i * 10**9, SENT_NS + i)
        fast, reference = to_proto(kind, *header, values), _proto_field_by_field(kind, *header, values)
        assert fast == reference
        assert fast.SerializeToString() == reference.SerializeToString()
        assert np.array_equal(from_proto(kind, fast), values)


def test_split_of_damaged_batches_returns_their_exact_framing_or_rejects_them():
    """2,000 batches cut short, lengthened, or with bytes changed: split either rejects one with a
    MalformedBatch reason, or returns datagrams that frame every byte after the header exactly."""
    rng = np.random.default_rng(7)
    good = _batch([_datagram(k) for k in range(12)])
    for _ in range(2000):
        data = bytearray(good[: rng.integers(0, len(good) + 1)]) + bytes(
            rng.integers(0, 256, rng.integers(0, 3))
        )
        for at in rng.integers(0, len(data), rng.integers(0, 4)) if len(data) else ():
            data[at] = rng.integers(0, 256)
        data[:4] = BATCH_MAGIC[: len(data)]
        try:
            datagrams = split(bytes(data))
        except MalformedBatch as exc:
            assert exc.reason in BATCH_REJECTS
            continue
        (count,) = struct.unpack_from("<H", data, 6)
        assert len(datagrams) == count
        assert b"".join(LENGTH.pack(len(d)) + d for d in datagrams) == bytes(data[BATCH_HEADER.size :])


@pytest.mark.bench
@pytest.mark.timeout(120)
def test_a_strangers_batches_cost_it_a_token_per_datagram_and_zero_length_entries_are_no_datagrams(
    tmp_path,
):
    """A stranger's junk in batches of 100 is charged as 100 datagrams would be: past the rate
    limit's burst the rest of a batch is counted unread (``batches.rate_limited``), and every junk
    datagram is accounted for: decoded and rejected, unread in a batch, or in a batch the socket's
    limit refused whole. A batch of zero-length entries (no datagram is shorter than its header)
    is malformed as a whole: nothing of it is decoded."""
    (port,) = free_ports(1)
    recorder = subprocess.Popen(
        [sys.executable, "-m", "recorder.recorder", "--bind", f"127.0.0.1:{port}", "--mcap",
         str(tmp_path / "run.mcap"), "--rerun", "off", "--exit-after-s", "1", "--no-idle", "--nice", "0",
         "--out", str(tmp_path), "--control-from", "127.0.0.1:1"],
        stdout=subprocess.PIPE, stderr=open(tmp_path / "recorder.stderr", "w"), text=True,
    )  # fmt: skip
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 22)
    junk = b"JUNK" + bytes(HEADER_SIZE - 4)  # a datagram's length, and no datagram of the protocol
    batches, per_batch = 60, 100
    empty = BATCH_HEADER.pack(BATCH_MAGIC, BATCH_VERSION, 0, 1000) + bytes(2 * 1000)
    try:
        assert recorder.stdout.readline().startswith("READY recorder"), (
            tmp_path / "recorder.stderr"
        ).read_text()
        stranger.sendto(empty, ("127.0.0.1", port))
        for _ in range(batches):  # 6,000 junk datagrams at once: three times the burst of 2,000
            stranger.sendto(_batch([junk] * per_batch), ("127.0.0.1", port))
        recorder.wait(EXIT_S)  # 1 s after the last datagram: everything read first
    finally:
        stranger.close()
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait()
    report = json.loads((tmp_path / "recorder.json").read_text())
    refused_batches = report["rate_limited"]  # whole batches the socket's limit did not read
    decoded = report["rejected"]["other"]
    unread = report["batches"]["rate_limited"]
    assert report["batches"]["rejected"]["batch_framing"] == 1  # the zero-length entries
    assert report["batches"]["received"] + refused_batches == batches
    assert decoded + unread + per_batch * refused_batches == batches * per_batch
    assert unread + per_batch * refused_batches > 0  # the limit held
    assert decoded <= 2000 + 20000 * 5  # the burst, and at most 5 s of the rate


def test_a_datagram_longer_than_a_read_is_dropped_unseen_and_counted():
    """A batch is at most 4096 bytes, what one read takes: a longer datagram (a batch framed to 4096
    bytes with more after it, say) would be cut to its first 4096 bytes and could pass as whole.
    The endpoint drops it unseen and counts it (``truncated``); the next datagram is read as usual."""
    receiver = Endpoint(("127.0.0.1", 0), "recorder")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        framed = _batch([b"S" * 100] * 40)  # 8 + 40 * 102 = 4088 bytes: a whole batch
        sock.sendto(framed + bytes(500), receiver.address)
        sock.sendto(framed, receiver.address)
        got = _first_received(receiver)
        assert got == [framed] and receiver.truncated == 1
    finally:
        receiver.close()
        sock.close()
