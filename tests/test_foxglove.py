"""Foxglove: the live view (`--foxglove`, a foxglove-sdk WebSocket server in the recorder) and the
MCAP carry the same frames, decoded here with the official foxglove-schemas-protobuf classes; an
ENU (Z-up) root frame above the NED world puts the canopy above the substage; the shipped layout
plots topics and fields that exist."""

from __future__ import annotations

import json
import re
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from host_load import EXIT_S
from mcap.reader import make_reader

from hil.bench.options import free_ports
from hil.io.foxglove_live import LAYOUT
from hil.io.protocol import FIELDS, ControlCode, MessageType, encode, payload
from hil.io.telemetry import CLASSES, LOG_TOPICS, body_positions, from_proto

ROOT = Path(__file__).resolve().parents[1]
OFFSETS = (np.array([0.0, 0.0, -20.0]), np.array([0.0, 0.0, 1.6]))  # the demo's heavy set, roughly


def _rotate(q, v):
    """``v`` rotated by the unit quaternion ``q`` (a foxglove Quaternion)."""
    w, u = q.w, np.array([q.x, q.y, q.z])
    v = np.asarray(v, dtype=float)
    return v + 2 * np.cross(u, np.cross(u, v) + w * v)


def _in_enu(tf_by_child: dict, child: str) -> np.ndarray:
    """The origin of frame ``child`` in the ENU root, through world."""
    root, tf = tf_by_child["world"], tf_by_child[child]
    t = tf.translation
    return _rotate(root.rotation, [t.x, t.y, t.z])


def _state(step: int) -> np.ndarray:
    return payload(
        MessageType.STATE, attitude=[0.02, -0.01, 0.3 + step * 1e-3], attitude_rate=0.0, body_rate=0.0,
        substage_attitude=[0.0, 0.0, 0.25], position=[100.0, 50.0, -800.0], velocity=[10.0, 0.0, 3.0],
        disturbance=0.0, applied_torque=0.0,
    )  # fmt: skip


@pytest.mark.bench
@pytest.mark.timeout(120)
def test_live_foxglove_view_and_mcap_have_the_frames_with_a_z_up_root(tmp_path):
    from websockets.sync.client import connect

    udp_port, ws_port = free_ports(2)
    mcap = tmp_path / "run.mcap"
    recorder = subprocess.Popen(
        [sys.executable, "-m", "recorder.recorder", "--bind", f"127.0.0.1:{udp_port}", "--mcap", str(mcap),
         "--rerun", "off", "--foxglove", f"127.0.0.1:{ws_port}", "--exit-after-s", "20", "--no-idle",
         "--nice", "0", "--out", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=open(tmp_path / "recorder.stderr", "w"), text=True,
    )  # fmt: skip
    import socket

    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    received: dict[str, list[bytes]] = {}
    try:
        assert recorder.stdout.readline().startswith("READY recorder"), (
            tmp_path / "recorder.stderr"
        ).read_text()
        sender.sendto(encode(MessageType.STATE, 0, 0, 0, values=_state(0)), ("127.0.0.1", udp_port))
        with connect(
            f"ws://127.0.0.1:{ws_port}", subprotocols=["foxglove.sdk.v1"], open_timeout=EXIT_S
        ) as ws:
            channels: dict[int, str] = {}
            deadline = time.monotonic() + EXIT_S
            while not {"/tf", "/plant/state", "/parafoil/pose"} <= set(channels.values()):
                assert time.monotonic() < deadline, channels
                message = ws.recv(timeout=EXIT_S)
                if isinstance(message, str) and json.loads(message).get("op") == "advertise":
                    channels.update({c["id"]: c["topic"] for c in json.loads(message)["channels"]})
                elif isinstance(message, str) and json.loads(message).get("op") == "serverInfo":
                    sender.sendto(
                        encode(MessageType.STATE, 1, 20, 0, values=_state(20)), ("127.0.0.1", udp_port)
                    )
            topic_of = {}
            subscriptions = []
            for number, (channel, topic) in enumerate(channels.items(), start=1):
                if topic in ("/tf", "/plant/state", "/parafoil/pose"):
                    subscriptions.append({"id": number, "channelId": channel})
                    topic_of[number] = topic
            ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
            time.sleep(0.5)
            for k in range(2, 12):  # steps 40, 60, ...: each a pose step at 50 Hz
                sender.sendto(
                    encode(MessageType.STATE, k, 20 * k, 0, values=_state(20 * k)), ("127.0.0.1", udp_port)
                )
            deadline = time.monotonic() + EXIT_S

            def got_last() -> bool:  # the state of step 220, the last sent, has arrived
                states = received.get("/plant/state", [])
                return bool(states) and np.array_equal(
                    from_proto(MessageType.STATE, CLASSES["State"].FromString(states[-1])), _state(220)
                )

            while not got_last() or len(received.get("/tf", [])) < 30 or "/parafoil/pose" not in received:
                assert time.monotonic() < deadline, {t: len(v) for t, v in received.items()}
                message = ws.recv(timeout=EXIT_S)
                if isinstance(message, bytes) and message[0] == 1:  # message data: op, subscription, time
                    subscription, _log_time = struct.unpack_from("<IQ", message, 1)
                    received.setdefault(topic_of[subscription], []).append(message[13:])
        sender.sendto(encode(MessageType.CONTROL, 99, 0, 0, code=ControlCode.STOP), ("127.0.0.1", udp_port))
        assert recorder.wait(EXIT_S) == 0
    finally:
        sender.close()
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait()
    # live: the official classes decode the frames; the root frame is ENU above the NED world
    transforms = [FrameTransform.FromString(data) for data in received["/tf"]]
    by_child = {tf.child_frame_id: tf for tf in transforms}
    assert {(tf.parent_frame_id, tf.child_frame_id) for tf in transforms} == {
        ("enu", "world"), ("world", "parafoil"), ("world", "substage")}  # fmt: skip
    root = by_child["world"].rotation
    assert np.allclose(_rotate(root, [1, 0, 0]), [0, 1, 0])  # north is ENU's y
    assert np.allclose(_rotate(root, [0, 1, 0]), [1, 0, 0])  # east is ENU's x
    assert np.allclose(_rotate(root, [0, 0, 1]), [0, 0, -1])  # down is ENU's -z
    canopy, substage = _in_enu(by_child, "parafoil"), _in_enu(by_child, "substage")
    assert canopy[2] > substage[2] + 15  # the canopy flies above the substage, with z up
    last = _state(220)
    expected_canopy, _ = body_positions(last, *OFFSETS)
    assert np.allclose([by_child["parafoil"].translation.x, by_child["parafoil"].translation.y],
                       expected_canopy[:2], atol=1.0)  # fmt: skip
    pose = PoseInFrame.FromString(received["/parafoil/pose"][-1])
    assert pose.frame_id == "world"
    state = CLASSES["State"].FromString(received["/plant/state"][-1])
    assert np.array_equal(from_proto(MessageType.STATE, state), last)
    # the MCAP has the same: the same bytes on the same topics
    with open(mcap, "rb") as f:
        logged = {}
        for _, channel, message in make_reader(f).iter_messages(topics=["/tf", "/plant/state"]):
            logged.setdefault(channel.topic, []).append(message.data)
    assert received["/plant/state"] == logged["/plant/state"][-len(received["/plant/state"]) :]
    assert FrameTransform.FromString(logged["/tf"][0]).parent_frame_id == "enu"
    report = json.loads((tmp_path / "recorder.json").read_text())
    assert (
        report["foxglove"] == f"ws://127.0.0.1:{ws_port}"
        and report["foxglove_messages"]["/plant/state"] == 12
    )


def test_the_shipped_layout_plots_topics_and_fields_that_exist():
    """Every message path of docs/foxglove/parafoil-hil.json is a topic of the MCAP (LOG_TOPICS)
    and a field of its layout; the 3-D panel's display frame is the Z-up root."""
    layout = json.loads((ROOT / LAYOUT).read_text())
    topics = {topic: schema for topic, schema, _, _ in LOG_TOPICS}
    fields = {f"/{k.name.lower()}": FIELDS[k] for k in FIELDS}
    by_topic = {t: FIELDS[k] for k in FIELDS for t in topics if t.endswith(f"/{k.name.lower()}")}
    paths = re.findall(r'"(?:value|topicPath)": "([^"]+)"', json.dumps(layout))
    assert len(paths) >= 10 and fields
    for path in paths:
        topic, _, rest = path.partition(".")
        assert topic in topics, path
        if rest:
            name, _, part = rest.partition(".")
            assert name in by_topic[topic] and part in ("x", "y", "z"), path
    panels = set(layout["configById"])
    assert panels == set(re.findall(r'"([A-Za-z0-9]+![a-z]+)"', json.dumps(layout["layout"])))
    assert layout["configById"]["3D!canopy"]["followTf"] == "enu"
