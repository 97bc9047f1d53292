"""The live Foxglove view of a run: a ``foxglove-sdk`` WebSocket server in the recorder.

``hil run --foxglove [HOST:PORT]`` (or ``hil record --foxglove``) starts it, on 127.0.0.1:8765 by
default. The recorder, which already receives a copy of every datagram off the real-time path,
hands each message it writes to the MCAP to :meth:`FoxgloveLive.write` as well: the same topics,
the same protobuf schemas (:mod:`hil.io.telemetry`), the same bytes. So Foxglove shows live what it
shows from the MCAP afterwards, with the layout shipped in ``docs/foxglove/parafoil-hil.json``.
Nothing here can block the loop: the recorder runs below the bench's priority, and the SDK sends
from its own threads, dropping what a slow client cannot take.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from hil.io.telemetry import SCHEMAS, file_descriptor_set

if TYPE_CHECKING:
    import foxglove

DEFAULT_ADDRESS = "127.0.0.1:8765"
LAYOUT = "docs/foxglove/parafoil-hil.json"


class FoxgloveLive:
    """A Foxglove WebSocket server with one protobuf channel per topic, made on first use."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, name: str = "parafoil-hil") -> None:
        import foxglove

        self._foxglove = foxglove
        self.context = foxglove.Context()  # its own: channels and server bound to each other only
        self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context)
        self.host, self.port = host, self.server.port  # the port it got (the server's reads 0 once stopped)
        self.channels: dict[str, foxglove.Channel] = {}
        self.counts: dict[str, int] = {}

    @classmethod
    def at(cls, address: str) -> FoxgloveLive:
        """A server at ``HOST:PORT`` (``--foxglove``); a clear error for anything else."""
        host, sep, port = address.rpartition(":")
        if not sep or not host or not port.isdigit():
            raise ValueError(f"--foxglove {address!r} is not HOST:PORT")
        return cls(host, int(port))

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def channel(self, topic: str, schema: str) -> Any:
        if topic not in self.channels:
            fox = self._foxglove
            self.channels[topic] = fox.Channel(
                topic,
                message_encoding="protobuf",
                schema=fox.Schema(
                    name=schema, encoding="protobuf", data=file_descriptor_set(SCHEMAS[schema].DESCRIPTOR)
                ),
                context=self.context,
            )
        return self.channels[topic]

    def write(self, topic: str, schema: str, message, log_time_ns: int) -> None:
        """One message (a protobuf message of ``schema``) to every subscribed client."""
        self.channel(topic, schema).log(message.SerializeToString(), log_time=log_time_ns)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def close(self) -> None:
        self.server.stop()
