"""The recorder's batches: many datagrams of one process sent to the recorder as one datagram.

Every bench process sends the recorder a copy of each datagram it sends (and the plant a TIMING
per step). One ``sendto`` each costs about 10 us of the loop's CPU; the copies are instead
appended to a :class:`CopyBatch`, which goes out as ONE datagram when the next copy would not
fit in :data:`BATCH_BYTES`, when its oldest copy is :data:`BATCH_AGE_NS` old, and when the
process closes its endpoint.

Layout (little endian; ``docs/protocol.md``, "Batches to the recorder"): an 8-byte header
``<4sBBH`` (magic ``PFHB``, version, reserved 0, the number of datagrams), then each datagram as
a uint16 length followed by its bytes, exactly the bytes it would have been sent alone. The
recorder splits a batch with :func:`split` and handles each datagram as if it had come alone:
same decode, same checks, same counters. A batch whose framing does not hold (too short, another
version, a length that runs past the end, bytes left over, a count that differs) is dropped as
a whole before any of its datagrams is looked at, and counted by its reason
(:data:`BATCH_REJECTS`).
"""

from __future__ import annotations

import struct
from collections.abc import Callable

from hil.io.protocol import HEADER_SIZE, Slot

BATCH_MAGIC = b"PFHB"  # not the datagrams' PFHL: the recorder tells a batch from a datagram by it
BATCH_VERSION = 1
BATCH_FIELDS = (
    Slot("magic", "4s", f"`{BATCH_MAGIC.decode()}`"),
    Slot("version", "B", str(BATCH_VERSION)),
    Slot("reserved", "B", "0"),
    Slot("count", "H", "the number of datagrams that follow"),
)
BATCH_HEADER = struct.Struct("<" + "".join(slot.code for slot in BATCH_FIELDS))  # <4sBBH
LENGTH = struct.Struct("<H")  # the length of each datagram, before its bytes
BATCH_BYTES = 4096
"""The largest batch, in bytes: what one ``recvmsg`` of the recorder's endpoint reads
(:meth:`hil.realtime.transport.Endpoint.receive_all`), far under the loopback datagram limit and
the recorder's 8 MB socket buffer. About 12 steps of the plant (STATE and TIMING), 25 of the
controller or the bridge."""
BATCH_AGE_NS = 5_000_000
"""A batch is sent when its oldest copy is this old (monotonic clock, checked as each copy is
added): the live view lags a real-time run by at most 5 ms and one step."""
BATCH_REJECTS = {
    "batch_size": "shorter than the 8-byte batch header",
    "batch_version": "not this batch version",
    "batch_framing": "the lengths do not cut the rest into exactly `count` datagrams (one runs past "
    "the end, one is shorter than a datagram's 32-byte header, bytes are left over, or there are more "
    "or fewer)",
}


class MalformedBatch(ValueError):
    """A batch whose framing does not hold; ``reason`` is a key of :data:`BATCH_REJECTS`."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def is_batch(data: bytes) -> bool:
    return data[:4] == BATCH_MAGIC


def split(data: bytes) -> list[bytes]:
    """The datagrams of a batch, in the order they were added, or :class:`MalformedBatch`.

    The whole framing is checked before anything is returned, so a malformed batch gives none of
    its datagrams; each datagram returned still has to pass every check of a datagram."""
    size = len(data)
    if size < BATCH_HEADER.size:
        raise MalformedBatch("batch_size", f"{size} bytes")
    _magic, version, _reserved, count = BATCH_HEADER.unpack_from(data)
    if version != BATCH_VERSION:
        raise MalformedBatch("batch_version", str(version))
    view = memoryview(data)
    out = []
    offset = BATCH_HEADER.size
    unpack = LENGTH.unpack_from
    while offset < size:
        if offset + LENGTH.size > size:
            raise MalformedBatch("batch_framing", f"a length cut at byte {offset} of {size}")
        (length,) = unpack(data, offset)
        offset += LENGTH.size
        if length < HEADER_SIZE:  # no datagram is shorter than its header: a count stays <= 120
            raise MalformedBatch("batch_framing", f"a {length}-byte datagram at byte {offset}")
        if offset + length > size:
            raise MalformedBatch("batch_framing", f"a {length}-byte datagram at byte {offset} of {size}")
        out.append(bytes(view[offset : offset + length]))
        offset += length
    if len(out) != count:
        raise MalformedBatch("batch_framing", f"{len(out)} datagrams, the header says {count}")
    return out


class CopyBatch:
    """The datagrams waiting to go to the recorder as one batch, and when it goes.

    :meth:`add` appends a datagram; the batch goes to ``send`` (the endpoint's, which never
    raises) first if the datagram would not fit in ``limit`` bytes, and after it once the oldest
    datagram in the batch is ``max_age_ns`` old. :meth:`flush` sends what is waiting. A datagram
    too large for any batch goes to ``send`` on its own, as it is (the recorder takes both)."""

    def __init__(
        self,
        send: Callable[[bytes | bytearray], None],
        limit: int = BATCH_BYTES,
        max_age_ns: int = BATCH_AGE_NS,
    ) -> None:
        self.send, self.limit, self.max_age_ns = send, limit, max_age_ns
        self.buffer = bytearray(BATCH_HEADER.size)  # the header, written when the batch is sent
        self.count = 0
        self.oldest_ns = 0  # monotonic ns: when the first datagram of the batch was added

    def add(self, data: bytes, now_ns: int) -> None:
        """Append ``data``, added at ``now_ns`` (monotonic), sending the batch when it is due."""
        buffer = self.buffer
        if len(buffer) + LENGTH.size + len(data) > self.limit:
            if self.count:
                self.flush()
                buffer = self.buffer
            if len(buffer) + LENGTH.size + len(data) > self.limit:  # larger than any batch
                self.send(data)
                return
        if not self.count:
            self.oldest_ns = now_ns
        buffer += _pack_length(len(data))
        buffer += data
        self.count += 1
        if now_ns - self.oldest_ns >= self.max_age_ns:
            self.flush()

    def flush(self) -> None:
        """Send the batch, if it holds any datagram, and start an empty one."""
        if self.count:
            data = self.buffer
            BATCH_HEADER.pack_into(data, 0, BATCH_MAGIC, BATCH_VERSION, 0, self.count)
            self.buffer, self.count = bytearray(BATCH_HEADER.size), 0
            self.send(data)


_pack_length = LENGTH.pack
