"""Protobuf schemas of the run log, derived from the wire layouts of :mod:`hil.io.protocol`.

One definition, two encodings: each float layout (``LAYOUTS``, ``FIELDS``) becomes a protobuf
message named after its type (``NAMES``) on the topic ``/sender/type`` (``TOPICS``), with the
header fields (``seq``, ``step``, ``sim_time_ns``, ``send_time_ns``) and one ``Vector3`` per field,
built at import time with ``descriptor_pb2``; the ``LinkStats`` message has the link counters of
``LINK_COUNTERS`` and ``LINK_TRANSIT``. So the MCAP schema cannot drift from the wire layout. Poses
go out as the Foxglove schemas ``foxglove.FrameTransform`` and ``foxglove.PoseInFrame``, which
Foxglove and Rerun's MCAP importer show natively. The recorder (:mod:`recorder.recorder`) writes
the topics of ``LOG_TOPICS``; ``docs/recording.md`` shows them as a table (:mod:`hil.io.protocol_doc`).
"""

from __future__ import annotations

import math

import numpy as np
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.descriptor import FileDescriptor

from hil.io.protocol import (
    FIELDS,
    HEADER_FIELDS,
    LAYOUTS,
    LINK_COUNTERS,
    LINK_TRANSIT,
    MessageType,
    named,
    payload,
)

PACKAGE = "parafoil_hil"
# One protobuf message per float layout, named after its type, on the topic /sender/type.
NAMES = {kind: kind.name.capitalize() for kind in FIELDS}  # State, Command, Delivered, Timing
TOPICS = {kind: f"/{LAYOUTS[kind].sender}/{kind.name.lower()}" for kind in FIELDS}  # /plant/state, ...
# The header slots each message keeps (the ones that change from datagram to datagram).
HEADER_LOGGED = ("seq", "step", "sim_time_ns", "send_time_ns")
# The LinkStats message: the link's name, its counters, and percentiles of its one-way transit.
LINK_FIELDS = ("link", *LINK_COUNTERS, *(f"transit_{p}_us" for p in LINK_TRANSIT))

_D = descriptor_pb2.FieldDescriptorProto
_SCALARS = {"I": _D.TYPE_UINT32, "q": _D.TYPE_INT64}  # struct code of a header slot -> protobuf type
EVENT_FIELDS = (("kind", _D.TYPE_STRING), ("process", _D.TYPE_STRING), ("sim_time_s", _D.TYPE_DOUBLE),
                ("detail_json", _D.TYPE_STRING))  # fmt: skip
_POSES = "from the states, at `--pose-hz` (50 Hz)"
# Every topic of a run's MCAP (the recorder's): topic, schema, content, when. docs/recording.md
# shows it (hil.io.protocol_doc); tests/test_recording.py holds a run's MCAP to it.
LOG_TOPICS: tuple[tuple[str, str, str, str], ...] = (
    *(
        (TOPICS[k], f"{PACKAGE}.{NAMES[k]}", ", ".join(FIELDS[k]), f"{LAYOUTS[k].sender}, every step")
        for k in FIELDS
    ),
    ("/tf", "foxglove.FrameTransform", "enu → world (the Z-up root frame above the NED world), "
     "world → parafoil, world → substage", _POSES),
    ("/parafoil/pose", "foxglove.PoseInFrame", "the canopy's pose in the world", _POSES),
    ("/substage/pose", "foxglove.PoseInFrame", "the substage's pose in the world", _POSES),
    ("/events", f"{PACKAGE}.Event", ", ".join(name for name, _ in EVENT_FIELDS),
     "fault segments at the start; the processes' events (watchdog, missed frames, resets) at the end"),
    ("/links", f"{PACKAGE}.LinkStats", ", ".join(LINK_FIELDS), "per link, at the end"),
)  # fmt: skip


def _file() -> descriptor_pb2.FileDescriptorProto:
    proto = descriptor_pb2.FileDescriptorProto(name="parafoil_hil.proto", package=PACKAGE, syntax="proto3")
    vec = proto.message_type.add(name="Vector3")
    for number, axis in enumerate("xyz", start=1):
        vec.field.add(name=axis, number=number, type=_D.TYPE_DOUBLE, label=_D.LABEL_OPTIONAL)
    for kind, name in NAMES.items():
        msg = proto.message_type.add(name=name)
        header = [(slot.name, _SCALARS[slot.code]) for slot in HEADER_FIELDS if slot.name in HEADER_LOGGED]
        number = 1
        for field_name, field_type in header:
            msg.field.add(name=field_name, number=number, type=field_type, label=_D.LABEL_OPTIONAL)
            number += 1
        for field_name in FIELDS[kind]:
            msg.field.add(
                name=field_name,
                number=number,
                type=_D.TYPE_MESSAGE,
                type_name=f".{PACKAGE}.Vector3",
                label=_D.LABEL_OPTIONAL,
            )
            number += 1
    event = proto.message_type.add(name="Event")
    for number, (field_name, field_type) in enumerate(EVENT_FIELDS, start=1):
        event.field.add(name=field_name, number=number, type=field_type, label=_D.LABEL_OPTIONAL)
    links = proto.message_type.add(name="LinkStats")
    types = [_D.TYPE_STRING] + [_D.TYPE_UINT64] * len(LINK_COUNTERS) + [_D.TYPE_DOUBLE] * len(LINK_TRANSIT)
    for number, (field_name, field_type) in enumerate(zip(LINK_FIELDS, types, strict=True), start=1):
        links.field.add(name=field_name, number=number, type=field_type, label=_D.LABEL_OPTIONAL)
    return proto


_POOL = descriptor_pool.DescriptorPool()
_FILE = _POOL.Add(_file())
CLASSES = {
    name: message_factory.GetMessageClass(_POOL.FindMessageTypeByName(f"{PACKAGE}.{name}"))
    for name in (*NAMES.values(), "Event", "LinkStats", "Vector3")
}


def file_descriptor_set(descriptor) -> bytes:
    """The serialized FileDescriptorSet of a message type with all its dependencies (MCAP schema)."""
    files: dict[str, FileDescriptor] = {}

    def visit(fd: FileDescriptor) -> None:
        if fd.name in files:
            return
        for dep in fd.dependencies:
            visit(dep)
        files[fd.name] = fd

    visit(descriptor.file)
    fds = descriptor_pb2.FileDescriptorSet()
    for fd in files.values():
        fd.CopyToProto(fds.file.add())
    return fds.SerializeToString()


SCHEMAS = {
    **{f"{PACKAGE}.{name}": CLASSES[name] for name in (*NAMES.values(), "Event", "LinkStats")},
    "foxglove.FrameTransform": FrameTransform,
    "foxglove.PoseInFrame": PoseInFrame,
}


# The Vector3 fields of a message as protobuf wire bytes: per field its tag (number, wire type 2),
# its length (27), and x, y, z each as a tag (1, 2, 3; wire type 1) and a little-endian double.
_WIRE_VECTOR = np.dtype({"names": ["tag", "v"], "formats": ["u1", "<f8"], "offsets": [0, 1], "itemsize": 9})
_WIRE_FIELD = np.dtype(
    {"names": ["tag", "length", "xyz"], "formats": ["u1", "u1", (_WIRE_VECTOR, (3,))], "offsets": [0, 1, 2],
     "itemsize": 2 + 3 * _WIRE_VECTOR.itemsize}
)  # fmt: skip


def _wire_fields(kind: MessageType) -> np.ndarray:
    """The wire bytes of ``FIELDS[kind]`` with every value 0, as written by protobuf's rules."""
    first = len(HEADER_LOGGED) + 1  # the field numbers of _file(): the header's, then one per field
    wire = np.zeros(len(FIELDS[kind]), dtype=_WIRE_FIELD)
    wire["tag"] = [((first + i) << 3) | 2 for i in range(len(FIELDS[kind]))]
    wire["length"] = 3 * _WIRE_VECTOR.itemsize
    wire["xyz"]["tag"] = [(axis << 3) | 1 for axis in (1, 2, 3)]
    return wire


_WIRE = {kind: _wire_fields(kind) for kind in FIELDS}  # one buffer per layout, rewritten per message
_WIRE_VALUES = {kind: wire["xyz"]["v"] for kind, wire in _WIRE.items()}  # its doubles, (rows, 3), a view


def to_proto(kind: MessageType, seq: int, step: int, sim_ns: int, send_ns: int, values: np.ndarray):
    """A decoded wire message (``values`` in the rows of ``FIELDS[kind]``) as its protobuf message.

    The header fields are set; the vectors are parsed from their wire bytes, written into a
    preallocated buffer in one numpy assignment (about 2 us, against 5 us field by field; the
    message is the same, and so are the bytes it serializes to: ``tests/test_copies.py`` holds it
    to the field-by-field construction). Not thread-safe: the buffer is shared."""
    msg = CLASSES[NAMES[kind]](seq=seq, step=step, sim_time_ns=sim_ns, send_time_ns=send_ns)
    doubles = _WIRE_VALUES[kind]
    doubles[...] = np.reshape(values, doubles.shape)
    msg.MergeFromString(_WIRE[kind].tobytes())
    return msg


def from_proto(kind: MessageType, msg) -> np.ndarray:
    """A protobuf message back as the wire message's ``values`` (rows of ``FIELDS[kind]``)."""
    return payload(kind, **{name: _xyz(getattr(msg, name)) for name in FIELDS[kind]})


def _xyz(vec) -> tuple[float, float, float]:
    return vec.x, vec.y, vec.z


def link_stats(link: str, report: dict):
    """The ``/links`` LinkStats message of one link of the run summary (``summary.json``'s ``links``)."""
    transit = report.get("transit_us") or {}
    return CLASSES["LinkStats"](
        link=link,
        **{name: report[name] for name in LINK_COUNTERS},
        **{f"transit_{p}_us": transit.get(p) or 0.0 for p in LINK_TRANSIT},
    )


def quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """``(x, y, z, w)`` of the 3-2-1 Euler rotation body -> NED."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    )


def body_positions(state: np.ndarray, canopy_offset: np.ndarray, substage_offset: np.ndarray):
    """World (NED) positions of the canopy and substage CGs from a STATE payload (rows of FIELDS)."""
    return _positions(named(MessageType.STATE, state), canopy_offset, substage_offset)


def _positions(state: np.ndarray, canopy_offset: np.ndarray, substage_offset: np.ndarray):
    rp = _rotation(state["attitude"]) @ canopy_offset
    rb = _rotation(state["substage_attitude"]) @ substage_offset
    return state["position"] + rp, state["position"] + rb


def _rotation(att: np.ndarray) -> np.ndarray:
    """Body -> NED rotation matrix of 3-2-1 Euler angles."""
    x, y, z, w = quaternion(*att)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


# The Z-up root frame: ENU (x east, y north, z up) above the NED ``world`` of the poses. A point of
# the world (north, east, down) is (east, north, -down) in it: the rotation of 180 degrees about
# (1, 1, 0)/sqrt(2). Foxglove's 3-D panel draws its display frame with z up, so with ``enu`` as
# that frame the canopy flies above the substage.
ROOT_FRAME = "enu"
NED_IN_ENU = (math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0)  # (x, y, z, w) of world -> enu


def pose_messages(log_ns: int, state: np.ndarray, offsets: tuple[np.ndarray, np.ndarray]):
    """``[(topic, message)]``: the FrameTransforms and PoseInFrames of one STATE, with the
    ``enu -> world`` transform first (sent with each, so that a viewer joining late has it too)."""
    state = named(MessageType.STATE, state)
    canopy, substage = _positions(state, *offsets)
    sec, nsec = divmod(log_ns, 1_000_000_000)
    root = FrameTransform(parent_frame_id=ROOT_FRAME, child_frame_id="world")
    root.timestamp.seconds, root.timestamp.nanos = sec, nsec
    root.rotation.x, root.rotation.y, root.rotation.z, root.rotation.w = NED_IN_ENU
    out = [("/tf", root)]
    for frame, att, pos in (
        ("parafoil", state["attitude"], canopy),
        ("substage", state["substage_attitude"], substage),
    ):
        q = quaternion(*att)
        tf = FrameTransform(parent_frame_id="world", child_frame_id=frame)
        tf.timestamp.seconds, tf.timestamp.nanos = sec, nsec
        tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in pos)
        tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = q
        out.append(("/tf", tf))
        pose = PoseInFrame(frame_id="world")
        pose.timestamp.seconds, pose.timestamp.nanos = sec, nsec
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = (float(v) for v in pos)
        pose.pose.orientation.x, pose.pose.orientation.y, pose.pose.orientation.z, pose.pose.orientation.w = q
        out.append((f"/{frame}/pose", pose))
    return out
