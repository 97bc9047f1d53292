"""Protobuf schemas of the run log, derived from the wire layouts of :mod:`hil.io.protocol`.

One definition, two encodings: each float layout (``FIELDS``) becomes a protobuf message with the
header fields (``seq``, ``step``, ``sim_time_ns``, ``send_time_ns``) and one ``Vector3`` per field,
built at import time with ``descriptor_pb2``. So the MCAP schema cannot drift from the
wire layout. Poses go out as the Foxglove schemas ``foxglove.FrameTransform`` and
``foxglove.PoseInFrame``, which Foxglove and Rerun's MCAP importer show natively.

Topics written by the recorder (:mod:`recorder.recorder`):

| topic | schema | from |
|---|---|---|
| ``/plant/state`` | ``parafoil_hil.State`` | plant, every step |
| ``/controller/command`` | ``parafoil_hil.Command`` | controller, every step |
| ``/bridge/delivered`` | ``parafoil_hil.Delivered`` | bridge, every step |
| ``/plant/timing`` | ``parafoil_hil.Timing`` | plant, every step |
| ``/tf`` | ``foxglove.FrameTransform`` | world -> parafoil and world -> substage, from the state |
| ``/parafoil/pose``, ``/substage/pose`` | ``foxglove.PoseInFrame`` | from the state |
| ``/events`` | ``parafoil_hil.Event`` | fault schedule (at start), process events (at the end) |
| ``/links`` | ``parafoil_hil.LinkStats`` | per-link counters and transit (at the end) |
"""

from __future__ import annotations

import math

import numpy as np
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.descriptor import FileDescriptor

from hil.io.protocol import FIELDS, MessageType

PACKAGE = "parafoil_hil"
TOPICS = {
    MessageType.STATE: "/plant/state",
    MessageType.COMMAND: "/controller/command",
    MessageType.DELIVERED: "/bridge/delivered",
    MessageType.TIMING: "/plant/timing",
}
NAMES = {
    MessageType.STATE: "State",
    MessageType.COMMAND: "Command",
    MessageType.DELIVERED: "Delivered",
    MessageType.TIMING: "Timing",
}

_D = descriptor_pb2.FieldDescriptorProto


def _file() -> descriptor_pb2.FileDescriptorProto:
    proto = descriptor_pb2.FileDescriptorProto(name="parafoil_hil.proto", package=PACKAGE, syntax="proto3")
    vec = proto.message_type.add(name="Vector3")
    for number, axis in enumerate("xyz", start=1):
        vec.field.add(name=axis, number=number, type=_D.TYPE_DOUBLE, label=_D.LABEL_OPTIONAL)
    for kind, name in NAMES.items():
        msg = proto.message_type.add(name=name)
        header = (("seq", _D.TYPE_UINT32), ("step", _D.TYPE_UINT32), ("sim_time_ns", _D.TYPE_INT64),
                  ("send_time_ns", _D.TYPE_INT64))  # fmt: skip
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
    for number, (field_name, field_type) in enumerate(
        (("kind", _D.TYPE_STRING), ("process", _D.TYPE_STRING), ("sim_time_s", _D.TYPE_DOUBLE),
         ("detail_json", _D.TYPE_STRING)),
        start=1,
    ):  # fmt: skip
        event.field.add(name=field_name, number=number, type=field_type, label=_D.LABEL_OPTIONAL)
    links = proto.message_type.add(name="LinkStats")
    for number, (field_name, field_type) in enumerate(
        (("link", _D.TYPE_STRING), ("sent", _D.TYPE_UINT64), ("received", _D.TYPE_UINT64),
         ("dropped", _D.TYPE_UINT64), ("rejected", _D.TYPE_UINT64), ("discarded", _D.TYPE_UINT64),
         ("transit_p50_us", _D.TYPE_DOUBLE), ("transit_p99_us", _D.TYPE_DOUBLE)),
        start=1,
    ):  # fmt: skip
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


def to_proto(kind: MessageType, seq: int, step: int, sim_ns: int, send_ns: int, values: np.ndarray):
    """A decoded wire message as its protobuf message."""
    msg = CLASSES[NAMES[kind]](seq=seq, step=step, sim_time_ns=sim_ns, send_time_ns=send_ns)
    for name, row in zip(FIELDS[kind], values, strict=True):
        vec = getattr(msg, name)
        vec.x, vec.y, vec.z = float(row[0]), float(row[1]), float(row[2])
    return msg


def from_proto(kind: MessageType, msg) -> np.ndarray:
    return np.array([[getattr(msg, n).x, getattr(msg, n).y, getattr(msg, n).z] for n in FIELDS[kind]])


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
    position = state[4]
    att_p, att_b = state[0], state[3]
    rp = _rotation(att_p) @ canopy_offset
    rb = _rotation(att_b) @ substage_offset
    return position + rp, position + rb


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


def pose_messages(log_ns: int, state: np.ndarray, offsets: tuple[np.ndarray, np.ndarray]):
    """``[(topic, message)]``: the FrameTransforms and PoseInFrames of one STATE."""
    canopy, substage = body_positions(state, *offsets)
    out = []
    sec, nsec = divmod(log_ns, 1_000_000_000)
    for frame, att, pos in (("parafoil", state[0], canopy), ("substage", state[3], substage)):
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
