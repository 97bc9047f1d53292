"""Payloads by name: the layouts of FIELDS built, encoded and read by field name, byte for byte as by row."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from hil.io.protocol import (
    CONTROL_PAYLOAD,
    DTYPES,
    FIELDS,
    HEADER,
    HEADER_SIZE,
    INDEX,
    LAYOUTS,
    SIZES,
    MessageType,
    decode,
    encode,
    named,
    payload,
)

FLOAT_KINDS = list(FIELDS)


def test_the_wire_formats_are_the_documented_ones():
    """The header and the CONTROL payload are built from their slots: the same struct formats as ever."""
    assert HEADER.format == "<4sBBHIIqq" and HEADER_SIZE == 32
    assert CONTROL_PAYLOAD.format == "<IId"
    assert {k: SIZES[k] for k in MessageType} == {
        MessageType.STATE: 32 + 7 * 24,
        MessageType.COMMAND: 32 + 5 * 24,
        MessageType.DELIVERED: 32 + 5 * 24,
        MessageType.CONTROL: 32 + 16,
        MessageType.TIMING: 32 + 2 * 24,
    }
    assert FIELDS[MessageType.STATE] == (
        "attitude", "attitude_rate", "body_rate", "substage_attitude", "position", "velocity", "disturbance",
    )  # fmt: skip
    assert set(LAYOUTS) == set(FIELDS) == set(DTYPES) == set(MessageType) - {MessageType.CONTROL}


@pytest.mark.parametrize("kind", FLOAT_KINDS)
def test_payload_by_name_is_the_rows_in_field_order(kind):
    rng = np.random.default_rng(int(kind))
    by_name = {name: rng.normal(size=3) for name in reversed(FIELDS[kind])}  # any keyword order
    values = payload(kind, **by_name)
    assert values.shape == (len(FIELDS[kind]), 3) and values.dtype == np.float64
    for row, name in enumerate(FIELDS[kind]):  # the independent statement: row i is FIELDS[kind][i]
        assert np.array_equal(values[row], by_name[name])
        assert INDEX[kind][name] == row
    # the structured dtype lays the named 3-vectors out exactly as the rows
    assert DTYPES[kind].itemsize == SIZES[kind] - HEADER_SIZE
    assert named(kind, values).tobytes() == values.tobytes()
    data = encode(kind, 3, 4, 5, values=values, send_time_ns=6)
    floats = struct.unpack_from(f"<{3 * len(FIELDS[kind])}d", data, HEADER_SIZE)
    assert floats == tuple(np.concatenate([by_name[name] for name in FIELDS[kind]]))
    message = decode(data)
    for name in FIELDS[kind]:
        assert np.array_equal(message.field(name), by_name[name])
        assert np.array_equal(message.fields[name], by_name[name])


@pytest.mark.parametrize("kind", FLOAT_KINDS)
def test_a_record_encodes_to_the_same_bytes_as_its_rows(kind):
    values = np.arange(3.0 * len(FIELDS[kind])).reshape(-1, 3)
    record = named(kind, values)
    assert encode(kind, 1, 2, 3, values=record, send_time_ns=4) == encode(kind, 1, 2, 3, values=values,
                                                                          send_time_ns=4)  # fmt: skip
    other = next(k for k in FLOAT_KINDS if k != kind)
    with pytest.raises(ValueError, match=other.name):
        encode(other, 1, 2, 3, values=record)


def test_named_is_a_view_writing_through_to_the_rows():
    values = np.zeros((len(FIELDS[MessageType.COMMAND]), 3))
    record = named(MessageType.COMMAND, values)
    record["bound"] = (1.0, 2.0, 3.0)
    record["torque"][2] = -4.0
    assert values[4].tolist() == [1.0, 2.0, 3.0] and values[0].tolist() == [0.0, 0.0, -4.0]
    with pytest.raises(ValueError):
        named(MessageType.STATE, values)  # 5 rows are not a STATE


def test_payload_needs_every_field_and_no_other():
    three = np.ones(3)
    with pytest.raises(ValueError, match=r"missing \['counters'\]"):
        payload(MessageType.TIMING, timing=three)
    with pytest.raises(ValueError, match=r"unknown \['counter'\]"):
        payload(MessageType.TIMING, timing=three, counter=three)
    with pytest.raises(ValueError):
        payload(MessageType.TIMING, timing=three, counters=np.ones(2))  # a field is a 3-vector
