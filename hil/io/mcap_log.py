"""The MCAP file of a run: protobuf channels with the schemas of :mod:`hil.io.telemetry`, Foxglove
poses of the two bodies, zstd chunks, metadata and attachments. The recorder process
(:mod:`recorder.recorder`) writes it; :mod:`hil.io.logfiles` reads and recovers it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from hil.config.parameters import load_parameter_set
from hil.io.protocol import FIELDS
from hil.io.telemetry import (
    SCHEMAS,
    file_descriptor_set,
)

DATA_KINDS = set(FIELDS)  # the float layouts: STATE, COMMAND, DELIVERED, TIMING


def body_offsets(scenario) -> tuple[np.ndarray, np.ndarray]:
    """Joint-to-CG vectors of canopy and substage (body axes) for the 3-D poses."""
    try:
        params = load_parameter_set(scenario.plant.parameter_set)
        return np.array(params.canopy.joint_to_cg_m), np.array(params.payload.joint_to_cg_m)
    except Exception:
        return np.array([0.0, 0.0, -20.0]), np.array([0.0, 0.0, 1.6])


class McapLog:
    """An MCAP file with the project's schemas and channels registered on first use."""

    def __init__(self, path: Path, chunk_size: int) -> None:
        self.path = path
        self.file = open(path, "wb")
        self.writer = Writer(self.file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self.error: str | None = None
        self.guarded(self.writer.start, "", "parafoil-hil")

    def channel(self, topic: str, schema: str) -> int:
        if topic not in self.channels:
            if schema not in self.schemas:
                self.schemas[schema] = self.writer.register_schema(
                    name=schema, encoding="protobuf", data=file_descriptor_set(SCHEMAS[schema].DESCRIPTOR)
                )
            self.channels[topic] = self.writer.register_channel(
                topic=topic, message_encoding="protobuf", schema_id=self.schemas[schema]
            )
        return self.channels[topic]

    def write(
        self, topic: str, schema: str, message, log_time: int, publish_time: int, sequence: int = 0
    ) -> None:
        if self.error:
            return
        try:
            self.writer.add_message(
                channel_id=self.channel(topic, schema),
                log_time=log_time,
                data=message.SerializeToString(),
                publish_time=publish_time,
                sequence=sequence,
            )
            self.counts[topic] = self.counts.get(topic, 0) + 1
        except OSError as exc:
            self.error = f"writing {self.path}: {exc.strerror or exc}"

    def guarded(self, action, *args) -> None:
        """Run a writer call; an OSError (full disk, I/O error) is recorded, never raised."""
        if self.error:
            return
        try:
            action(*args)
        except OSError as exc:
            self.error = f"writing {self.path}: {exc.strerror or exc}"

    def finish(self) -> None:
        if self.file.closed:
            return
        self.guarded(self.writer.finish)
        try:
            self.file.close()
        except OSError as exc:
            self.error = self.error or f"closing {self.path}: {exc.strerror or exc}"
