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
    HEADER_OFFSETS,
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
    assert HEADER_OFFSETS == {"magic": 0, "version": 4, "type": 5, "flags": 6, "seq": 8, "step": 12,
                              "sim_time_ns": 16, "send_time_ns": 24}  # fmt: skip
    assert CONTROL_PAYLOAD.format == "<IId"
    assert {k: SIZES[k] for k in MessageType} == {
        MessageType.STATE: 32 + 8 * 24,
        MessageType.COMMAND: 32 + 5 * 24,
        MessageType.DELIVERED: 32 + 5 * 24,
        MessageType.CONTROL: 32 + 16,
        MessageType.TIMING: 32 + 3 * 24,
    }
    assert FIELDS[MessageType.STATE] == (
        "attitude", "attitude_rate", "body_rate", "substage_attitude", "position", "velocity", "disturbance",
        "applied_torque",
    )  # fmt: skip
    assert FIELDS[MessageType.TIMING] == ("timing", "counters", "brakes")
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
        payload(MessageType.TIMING, timing=three, brakes=three)
    with pytest.raises(ValueError, match=r"unknown \['counter'\]"):
        payload(MessageType.TIMING, timing=three, counter=three, brakes=three)
    with pytest.raises(ValueError):
        payload(MessageType.TIMING, timing=three, counters=np.ones(2), brakes=three)  # a field is a 3-vector


def test_topics_names_and_the_log_schemas_derive_from_the_layouts():
    from google.protobuf.descriptor import FieldDescriptor as F

    from hil.io.telemetry import CLASSES, NAMES, TOPICS

    assert TOPICS == {
        MessageType.STATE: "/plant/state",
        MessageType.COMMAND: "/controller/command",
        MessageType.DELIVERED: "/bridge/delivered",
        MessageType.TIMING: "/plant/timing",
    }
    assert NAMES == {MessageType.STATE: "State", MessageType.COMMAND: "Command",
                     MessageType.DELIVERED: "Delivered", MessageType.TIMING: "Timing"}  # fmt: skip
    for kind, name in NAMES.items():
        fields = [(f.name, f.number, f.type) for f in CLASSES[name].DESCRIPTOR.fields]
        header = [("seq", 1, F.TYPE_UINT32), ("step", 2, F.TYPE_UINT32), ("sim_time_ns", 3, F.TYPE_INT64),
                  ("send_time_ns", 4, F.TYPE_INT64)]  # fmt: skip
        assert fields == header + [(n, 5 + i, F.TYPE_MESSAGE) for i, n in enumerate(FIELDS[kind])]
    links = [(f.name, f.number, f.type) for f in CLASSES["LinkStats"].DESCRIPTOR.fields]
    assert links == [
        ("link", 1, F.TYPE_STRING), ("sent", 2, F.TYPE_UINT64), ("received", 3, F.TYPE_UINT64),
        ("lost", 4, F.TYPE_UINT64), ("rejected", 5, F.TYPE_UINT64), ("discarded", 6, F.TYPE_UINT64),
        ("transit_p50_us", 7, F.TYPE_DOUBLE), ("transit_p99_us", 8, F.TYPE_DOUBLE),
    ]  # fmt: skip


@pytest.mark.parametrize("kind", FLOAT_KINDS)
def test_a_message_goes_to_its_protobuf_field_by_field_name(kind):
    from hil.io.telemetry import from_proto, to_proto

    values = np.random.default_rng(7).normal(size=(len(FIELDS[kind]), 3))
    proto = to_proto(kind, 1, 2, 3, 4, values)
    for row, name in enumerate(FIELDS[kind]):
        vec = getattr(proto, name)
        assert [vec.x, vec.y, vec.z] == values[row].tolist()
    assert np.array_equal(from_proto(kind, proto), values)


def test_the_link_counters_are_the_ones_the_run_summary_and_linkstats_keep():
    """LINK_COUNTERS (the MCAP's /links) name keys of the summary's links; RECEIVER_COUNTERS
    name LinkStats attributes and report keys; /links messages carry them all."""
    from hil.bench.summary import _link
    from hil.io.protocol import LINK_COUNTERS, LINK_TRANSIT, RECEIVER_COUNTERS, LinkStats
    from hil.io.telemetry import link_stats

    stats = LinkStats("state")
    report = stats.as_dict()
    assert all(hasattr(stats, name) and name in report for name in RECEIVER_COUNTERS)
    assert set(report["rejected_by_reason"]) == set(stats.rejected) and set(stats.discarded) == set(
        report["discarded_by_reason"]
    )
    report.update(
        received=9, lost=2, discarded=3, rejected=1, last_seq=11, transit_us={"p50": 5.0, "p99": 7.5}
    )
    link = _link(14, report)
    assert set(LINK_COUNTERS) <= link.keys() and set(LINK_TRANSIT) <= link["transit_us"].keys()
    message = link_stats("state", link)
    assert (message.link, message.sent, message.received, message.lost, message.rejected,
            message.discarded, message.transit_p50_us, message.transit_p99_us) == (
        "state", 14, 9, 2 + 2, 1, 3, 5.0, 7.5)  # fmt: skip
    assert link_stats("state", {**link, "transit_us": None}).transit_p99_us == 0.0
