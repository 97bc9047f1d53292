"""The UDP protocol: every layout round-trips; every malformed datagram is rejected and counted."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.io.protocol import (
    FIELDS,
    FLAG_CRC,
    HEADER,
    HEADER_SIZE,
    MAGIC,
    SIZES,
    ControlCode,
    LinkStats,
    MessageType,
    ProtocolError,
    decode,
    encode,
    finite,
)

FLOAT_KINDS = [MessageType.STATE, MessageType.COMMAND, MessageType.DELIVERED]


@pytest.mark.parametrize("kind", FLOAT_KINDS)
def test_float_layouts_round_trip(kind):
    values = np.random.default_rng(1).normal(size=(len(FIELDS[kind]), 3)) * 1e5
    data = encode(kind, seq=7, step=12345, sim_time_ns=12_345_000_000, values=values, send_time_ns=99)
    assert len(data) == SIZES[kind] + 4  # CRC-32 trailer
    message = decode(data)
    assert (message.kind, message.seq, message.step, message.sim_time_ns, message.send_time_ns) == (
        kind, 7, 12345, 12_345_000_000, 99,
    )  # fmt: skip
    assert np.array_equal(message.values, values)  # doubles: nothing is lost
    assert np.array_equal(message.field(FIELDS[kind][-1]), values[-1])


@pytest.mark.parametrize("code", list(ControlCode))
def test_control_round_trips(code):
    message = decode(encode(MessageType.CONTROL, 1, 2, 3, code=code, argument=0.5))
    assert message.code == code and message.argument == 0.5


def test_layout_is_little_endian_and_fixed():
    """What a Simulink UDP Receive block would parse: 32-byte header, float64 LE, CRC-32 LE."""
    values = np.arange(24, dtype=float).reshape(8, 3)
    data = encode(MessageType.STATE, 1, 2, 3, values=values, send_time_ns=4)
    assert data[:4] == MAGIC
    assert struct.unpack_from("<BBHIIqq", data, 4) == (2, 1, FLAG_CRC, 1, 2, 3, 4)
    assert struct.unpack_from("<24d", data, HEADER_SIZE) == tuple(range(24))
    assert struct.unpack_from("<I", data, HEADER_SIZE + 192)[0] == zlib.crc32(data[: HEADER_SIZE + 192])
    assert HEADER_SIZE == 32 and SIZES[MessageType.STATE] == 32 + 24 * 8
    # a sender without a CRC clears the flag and omits it; that is accepted too
    plain = encode(MessageType.STATE, 1, 2, 3, values=values, send_time_ns=4, flags=0)
    assert len(plain) == SIZES[MessageType.STATE] and np.array_equal(decode(plain).values, values)


@pytest.mark.parametrize("kind", list(MessageType))
def test_every_single_bit_flip_is_rejected(kind):
    """With the CRC, no one-bit corruption (netem's corrupt) gets through, wherever it hits."""
    good = _good(kind, crc=True)
    for bit in range(len(good) * 8):
        bad = bytearray(good)
        bad[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(ProtocolError):
            decode(bytes(bad))


def _good(kind: MessageType, crc: bool) -> bytes:
    flags = FLAG_CRC if crc else 0
    if kind == MessageType.CONTROL:
        return encode(kind, 1, 1, 1, code=ControlCode.STOP, flags=flags)
    return encode(kind, 1, 1, 1, values=np.zeros((len(FIELDS[kind]), 3)), flags=flags)


def _malformed(kind: MessageType) -> dict[str, bytes]:
    good = _good(kind, crc=False)
    header = HEADER.unpack_from(good)
    cases = {
        "size": good[:-1],
        "short": good[:10],
        "magic": b"XXXX" + good[4:],
        "version": HEADER.pack(header[0], 9, *header[2:]) + good[HEADER_SIZE:],
        "type": HEADER.pack(header[0], header[1], 42, *header[3:]) + good[HEADER_SIZE:],
        "long": good + b"\0",
    }
    if kind == MessageType.CONTROL:
        cases["code"] = good[:HEADER_SIZE] + struct.pack("<IId", 99, 0, 0.0)
        cases["nonfinite"] = good[:HEADER_SIZE] + struct.pack("<IId", 1, 0, float("inf"))
    else:
        nan = bytearray(good)
        nan[HEADER_SIZE + 8 : HEADER_SIZE + 16] = struct.pack("<d", float("nan"))
        cases["nonfinite"] = bytes(nan)
    checked = bytearray(_good(kind, crc=True))
    checked[HEADER_SIZE] ^= 0x10
    cases["checksum"] = bytes(checked)
    return cases


EXPECTED = {"size": "size", "short": "size", "long": "size", "magic": "magic", "version": "version",
            "type": "type", "code": "code", "nonfinite": "nonfinite", "checksum": "checksum"}  # fmt: skip


@pytest.mark.parametrize("kind", list(MessageType))
def test_malformed_datagrams_are_rejected_with_their_reason_and_counted(kind):
    stats = LinkStats("test")
    cases = _malformed(kind)
    for name, data in cases.items():
        with pytest.raises(ProtocolError) as info:
            decode(data)
        assert info.value.reason == EXPECTED[name], name
        assert stats.accept(data, set(MessageType)) is None
    assert sum(stats.rejected.values()) == len(cases)
    assert stats.received == 0


def test_a_valid_datagram_of_the_wrong_type_is_rejected_where_it_is_not_expected():
    stats = LinkStats("plant")
    data = encode(MessageType.STATE, 1, 1, 1, values=np.zeros((len(FIELDS[MessageType.STATE]), 3)))
    assert stats.accept(data, {MessageType.DELIVERED, MessageType.CONTROL}) is None
    assert stats.rejected["type"] == 1


def test_sequence_gaps_count_as_lost():
    stats = LinkStats("x")
    for seq in (0, 1, 2, 5, 6, 9):
        stats.accept(
            encode(MessageType.STATE, seq, seq, 0, values=np.zeros((len(FIELDS[MessageType.STATE]), 3))),
            {MessageType.STATE},
        )
    assert stats.received == 6 and stats.lost == 4


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_only_ever_raise_protocol_errors(data):
    try:
        message = decode(data)
    except ProtocolError:
        return
    assert message.kind in MessageType  # a valid datagram by chance must decode cleanly


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(FLOAT_KINDS), st.integers(0, 200), st.integers(0, 255))
def test_mutated_datagrams_never_decode_to_non_finite_values(kind, position, byte):
    good = bytearray(encode(kind, 1, 1, 1, values=np.ones((len(FIELDS[kind]), 3))))
    good[position % len(good)] = byte
    try:
        message = decode(bytes(good))
    except ProtocolError:
        return
    assert np.isfinite(message.values).all()


@pytest.mark.parametrize("kind", FLOAT_KINDS + [MessageType.TIMING])
def test_every_non_finite_value_anywhere_is_rejected_and_large_finite_ones_are_not(kind):
    """decode's finite check is one sum of the payload's floats (finite when they all are), with a
    look at each value when the sum is not: NaN, +inf and -inf at every position are rejected, and
    finite values whose sum overflows (1e308 each) or cancels (inf - inf is NaN) decide right."""
    n = 3 * len(FIELDS[kind])
    for position in range(n):
        for bad in (float("nan"), float("inf"), float("-inf")):
            values = np.ones(n)
            values[position] = bad
            with pytest.raises(ProtocolError) as caught:
                decode(encode(kind, 1, 1, 1, values=values))
            assert caught.value.reason == "nonfinite"
    huge = np.full(n, 1e308)  # their sum overflows to +inf: the look at each value accepts them
    assert sum(huge.tolist()) == float("inf") and np.array_equal(
        decode(encode(kind, 1, 1, 1, values=huge)).values.ravel(), huge
    )
    mixed = np.full(n, 1e308)
    mixed[-1] = -np.inf  # the sum passes through +inf then meets -inf: NaN, rejected
    with pytest.raises(ProtocolError, match="nonfinite"):
        decode(encode(kind, 1, 1, 1, values=mixed))
    assert finite((1.0, -1.0)) and not finite((float("inf"), float("-inf"))) and finite(())


def test_decoded_values_are_writable_arrays_of_their_own_typed_as_the_kernels_expect():
    """The values of a decoded datagram: float64 (n_fields, 3), C-contiguous, aligned and writable,
    over memory of their own (two decodes of one datagram share nothing), bit for bit the payload;
    numba types them as it types a fresh ``np.zeros`` (no second compilation downstream)."""
    import numba

    kind = MessageType.STATE
    values = np.random.default_rng(3).normal(size=(len(FIELDS[kind]), 3))
    data = encode(kind, 1, 1, 1, values=values)
    first, second = decode(data).values, decode(data).values
    assert first.dtype == np.float64 and first.shape == values.shape
    assert first.flags.c_contiguous and first.flags.aligned and first.flags.writeable
    assert first.tobytes() == data[HEADER_SIZE : HEADER_SIZE + values.size * 8]
    assert numba.typeof(first) == numba.typeof(np.zeros(values.shape))
    first[0, 0] = 1e9
    assert second[0, 0] == values[0, 0] and decode(data).values[0, 0] == values[0, 0]


def _at(seq: int, step: int):
    return decode(
        encode(MessageType.STATE, seq, step, 0, values=np.zeros((len(FIELDS[MessageType.STATE]), 3))),
        {MessageType.STATE},
    )


def test_step_order_tells_a_reset_from_reordering_by_the_sequence_number():
    """A later datagram with an earlier step is a plant reset, even when step 0 was lost; an older
    datagram is reordering whatever its step (the controller once dropped step 0 as out of order
    when a pre-reset state was still waiting, and missed the reset)."""
    from hil.io.protocol import StepOrder

    order = StepOrder()
    seen = []
    for seq, step in [(0, 0), (1, 1), (3, 3), (2, 2), (4, 3), (5, 600), (7, 1), (6, 601), (8, 2), (9, 2)]:
        kind = order.classify(_at(seq, step))
        seen.append(kind)
        if kind == "reset":
            order.reset()
        if kind in ("new", "reset"):
            order.use(_at(seq, step))
    assert seen == [
        "new", "new", "new", "out_of_order",  # seq 2 came after seq 3
        "duplicate",  # step 3 resent under a new seq
        "new",
        "reset",  # step 1 after step 600, but sent later: the reset (its step 0 was lost)
        "out_of_order",  # a pre-reset straggler, step 601 but sent before the reset's datagram
        "new", "duplicate",
    ]  # fmt: skip
    restarted = StepOrder()
    restarted.use(_at(5000, 900))
    assert restarted.classify(_at(0, 0)) == "reset"  # the sender itself started again
    assert StepOrder.supersedes(_at(7, 1), _at(5, 600)) and not StepOrder.supersedes(_at(6, 601), _at(7, 1))
    assert not StepOrder.supersedes(_at(8, 1), _at(7, 1))  # the same step again: the waiting one stays
    wrapped = StepOrder()
    wrapped.use(_at(2**32 - 1, 10))
    assert wrapped.classify(_at(0, 11)) == "new" and wrapped.classify(_at(2**32 - 2, 9)) == "out_of_order"


def test_first_contact_reports_each_source_once_and_each_rejection_reason_once():
    from hil.io.protocol import MAX_PEERS, LinkStats

    seen = []
    link = LinkStats("state", on_peer=lambda kind, info: seen.append((kind, info)))
    good = [
        encode(MessageType.STATE, i, i, i * 1_000_000, values=np.zeros((len(FIELDS[MessageType.STATE]), 3)))
        for i in range(3)
    ]
    a, b = ("127.0.0.1", 5000), ("127.0.0.1", 5001)
    assert link.accept(good[0], {MessageType.STATE}, a) is not None
    assert link.accept(good[1], {MessageType.STATE}, a) is not None  # known: no second report
    assert link.accept(good[2], {MessageType.STATE}, b) is not None
    for _ in range(3):
        assert link.accept(b"XXXX" + good[0][4:], {MessageType.STATE}, a) is None
    assert link.accept(good[0][:-3], {MessageType.STATE}, a) is None
    kinds = [(kind, info["from"], info.get("reason")) for kind, info in seen]
    assert kinds == [
        ("peer_connected", "127.0.0.1:5000", None),
        ("peer_connected", "127.0.0.1:5001", None),
        ("peer_rejected", "127.0.0.1:5000", "magic"),
        ("peer_rejected", "127.0.0.1:5000", "size"),
    ]
    connected = seen[0][1]
    assert connected["fields"] == list(FIELDS[MessageType.STATE]) and connected["type"] == "STATE"
    assert connected["bytes"] == len(good[0]) and connected["sim_time_s"] == 0.0
    assert seen[2][1]["sim_time_s"] == 0.002  # the link's time: its last accepted datagram's
    assert link.rejected["magic"] == 3  # every rejection is still counted
    for port in range(6000, 6000 + 2 * MAX_PEERS):  # a flood of sources stays bounded
        link.accept(good[0], {MessageType.STATE}, ("127.0.0.1", port))
    assert len(link.peers) == MAX_PEERS
    assert [p["from"] for p in link.as_dict()["peers"]][:2] == ["127.0.0.1:5000", "127.0.0.1:5001"]
