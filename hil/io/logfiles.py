"""Run logs after the run: `hil replay` (MCAP to Rerun) and `hil recover` (a crashed MCAP made whole).

**Replay** reads the MCAP a run wrote and feeds its messages, in log-time order, to the same
:class:`hil.io.viewer.RerunLogger` the recorder used live, with the same blueprint. So the replay
shows what the live view showed. ``speed`` paces it: 1 is as the run happened, 0 is as fast as
possible.

**Recover** reads a file that was cut off (the recorder was killed with -9, or the disk filled)
with ``mcap``'s stream reader. Everything up to the last complete chunk comes back; it writes a
finished copy and says how many messages and how much time it recovered, and what was lost.
"""

from __future__ import annotations

import json
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from hil.io.telemetry import CLASSES, NAMES, from_proto
from hil.io.viewer import RerunLogger, open_stream

KINDS_BY_SCHEMA = {f"parafoil_hil.{name}": kind for kind, name in NAMES.items()}
EVENT_SCHEMA = "parafoil_hil.Event"


def run_metadata(path: Path) -> dict[str, str]:
    with open(path, "rb") as f:
        for record in make_reader(f).iter_metadata():
            if record.name == "run":
                return dict(record.metadata)
    return {}


def replay(
    path: Path, mode: str, speed: float = 0.0, scalar_hz: float = 100.0, log: Callable[[str], object] = print
) -> dict[str, Any]:
    """Replay ``path`` into Rerun (``mode`` as for ``hil run --rerun``); returns counts."""
    from hil.config.scenario import load_scenario
    from hil.io.mcap_log import body_offsets

    meta = run_metadata(path)
    step_s = float(meta.get("step_s", "0.001"))
    axes: tuple[str, ...] = ("yaw",)
    offsets = (np.array([0.0, 0.0, -20.0]), np.array([0.0, 0.0, 1.6]))
    try:
        scenario = load_scenario(meta["scenario"])
        axes, offsets = tuple(scenario.scenario.axes), body_offsets(scenario)
    except Exception:
        pass
    # a recording id of its own: a replay opened beside the live recording is not merged into it
    recording_id = f"{path.stem}-replay-{uuid.uuid4().hex[:8]}"
    stream, where, web = open_stream(
        mode, path.with_suffix(".replay.rrd"), recording_id=recording_id, axes=axes
    )
    viewer = RerunLogger(stream, step_s, offsets, scalar_hz=scalar_hz, axes=axes)
    counts: dict[str, int] = {}
    first_log, start = None, time.monotonic()
    with open(path, "rb") as f:
        reader = make_reader(f)
        for index, (schema, channel, message) in enumerate(reader.iter_messages(log_time_order=True)):
            if schema is not None and schema.name == EVENT_SCHEMA:
                event = CLASSES["Event"]()
                event.ParseFromString(message.data)
                viewer.event(event.kind, event.process, event.sim_time_s, event.detail_json, message.log_time)
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
                continue
            kind = KINDS_BY_SCHEMA.get(schema.name if schema else "")
            if kind is None:
                continue
            proto = CLASSES[NAMES[kind]]()
            proto.ParseFromString(message.data)
            viewer.message(kind, proto.step, from_proto(kind, proto), message.log_time, message.publish_time)
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if speed > 0:
                first_log = first_log if first_log is not None else message.log_time
                ahead = (message.log_time - first_log) / 1e9 / speed - (time.monotonic() - start)
                if ahead > 0.005:
                    viewer.flush()
                    time.sleep(ahead)
            if index % 5000 == 0:
                viewer.flush()
    viewer.close()
    log(f"replayed {sum(counts.values())} messages of {path} -> {where}")
    return {
        "messages": counts,
        "rerun": where,
        "scalars": viewer.logged_scalars,
        "poses": viewer.logged_poses,
        "events": viewer.logged_events,
        "recording_id": recording_id,
        "web": web,  # serve-web: the WebViewer serving the replay, for the caller to stop
    }


def recover(path: Path, out: Path | None = None, log: Callable[[str], object] = print) -> dict[str, Any]:
    """Write a finished copy of a truncated MCAP; report what came back and what was lost."""
    out = out or path.with_name(path.stem + ".recovered.mcap")
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[Message] = []
    metadata: list[Metadata] = []
    attachments: list[Attachment] = []
    error = None
    footer = False
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    messages.append(record)
                elif isinstance(record, Metadata):
                    metadata.append(record)
                elif isinstance(record, Attachment):
                    attachments.append(record)
                elif type(record).__name__ == "Footer":
                    footer = True
        except (McapError, EOFError, ValueError, OSError) as exc:  # the cut-off end
            error = f"{type(exc).__name__}: {exc}"
    messages.sort(key=lambda m: m.log_time)
    with open(out, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        writer.start(profile="", library="parafoil-hil recover")
        schema_ids = {sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in schemas.items()}
        channel_ids = {
            cid: writer.register_channel(
                c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), c.metadata
            )
            for cid, c in channels.items()
        }
        for md in metadata:
            writer.add_metadata(md.name, md.metadata)
        for a in attachments:
            writer.add_attachment(a.log_time, a.create_time, a.name, a.media_type, a.data)
        for m in messages:
            if m.channel_id in channel_ids:
                writer.add_message(channel_ids[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
        writer.finish()
    per_topic: dict[str, int] = {}
    for m in messages:
        topic = channels[m.channel_id].topic if m.channel_id in channels else "?"
        per_topic[topic] = per_topic.get(topic, 0) + 1
    report = {
        "input": str(path),
        "output": str(out),
        "was_finished": footer,
        "messages": len(messages),
        "per_topic": per_topic,
        "first_log_time_ns": messages[0].log_time if messages else None,
        "last_log_time_ns": messages[-1].log_time if messages else None,
        "stopped_at": error,
        "lost": "nothing (the file was finished)"
        if footer
        else "the messages of the chunk that was open when the writer stopped, after the last log time above",
    }
    log(json.dumps(report, indent=2))
    return report
