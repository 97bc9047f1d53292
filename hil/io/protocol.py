"""The bench's UDP protocol: fixed little-endian layouts a Simulink-style target can also speak.

Every datagram is a 32-byte header followed by a fixed payload of float64 values (or, for the
control channel, a code and an argument). ``docs/protocol.md`` has the byte tables, rendered from
the definitions here by :mod:`hil.io.protocol_doc`.

Header ``<4sBBHIIqq``: magic ``b"PFHL"``, version, type, flags, sequence number (per sender and
link, +1 per datagram), step index ``k`` the payload belongs to, simulation time (ns, ``k h``)
and send time (ns since the Unix epoch, the sender's wall clock).

:func:`decode` checks size, magic, version, type and that every value is finite; what fails
raises :class:`ProtocolError` with a reason, and :class:`LinkStats` counts it. Nothing that fails
a check reaches a controller, a servo or the dynamics.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import math
import struct
import time
import zlib
from collections import OrderedDict, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

Address = tuple[str, int]  # a sender's (host, port): the endpoints are IPv4

MAGIC = b"PFHL"
VERSION = 2
FLAG_CRC = 0x0001  # a CRC-32 (zlib) of the header and payload follows the payload
FLAG_AUTH = 0x0002  # a truncated HMAC-SHA256 tag of every byte before it ends the datagram
FLAGS = {
    FLAG_CRC: "a CRC-32 (zlib) of the header and payload follows the payload (set by the senders here "
    "without a key)",
    FLAG_AUTH: "a 16-byte HMAC-SHA256 tag of every byte before it (header, payload, and the CRC if bit 0 "
    "is set) ends the datagram (set by the senders here with a key, with bit 0 cleared)",
}
CRC = struct.Struct("<I")
TAG_SIZE = 16  # bytes of HMAC-SHA256 kept (128 bits)
MAX_PEERS = 64  # sources followed by the first-contact diagnostic (a forged-source flood stays bounded)
REPLAY_WINDOW_NS = 1_000_000_000  # authenticated datagrams older than this behind the newest are replays
SEQ_WINDOW = (
    64  # a data datagram is taken up to this many sequence numbers ahead of the newest (and < behind)
)
RESYNC_AFTER = 4  # consistent datagrams from one source that move a window somewhere new
MAX_CANDIDATES = 8  # sources whose far-off datagrams are followed as candidates at once
LOCKOUT_NS = 100_000_000  # refusing a peer's datagrams this long (wall time) is a lock-out (the peer timeout)


class MessageType(enum.IntEnum):
    STATE = 1  # plant -> controller
    COMMAND = 2  # controller -> bridge
    DELIVERED = 3  # bridge -> plant
    CONTROL = 4  # anyone -> plant (and plant -> peers: stop, reset)
    TIMING = 5  # plant -> recorder: the timing of one step


class ControlCode(enum.IntEnum):
    START = 1
    PAUSE = 2
    RESUME = 3
    SINGLE_STEP = 4
    RESET = 5
    STOP = 6


@dataclass(frozen=True)
class Slot:
    """One fixed-size field of the header or the CONTROL payload: its name, ``struct`` code and meaning."""

    name: str
    code: str
    meaning: str


def _enumerate(members: Iterable[enum.Enum]) -> str:
    return ", ".join(f"{m.value} {m.name}" for m in members)


HEADER_FIELDS = (
    Slot("magic", "4s", f"`{MAGIC.decode()}`"),
    Slot("version", "B", str(VERSION)),
    Slot("type", "B", _enumerate(MessageType)),
    Slot(
        "flags",
        "H",
        "; ".join(f"bit {flag.bit_length() - 1}: {what}" for flag, what in FLAGS.items())
        + "; other bits reserved",
    ),
    Slot("seq", "I", "per sender and link, +1 per datagram; gaps count as lost"),
    Slot("step", "I", "the plant step `k` this payload belongs to"),
    Slot("sim_time_ns", "q", "`k h` in ns"),
    Slot("send_time_ns", "q", "sender's wall clock, ns since the Unix epoch"),
)
HEADER = struct.Struct("<" + "".join(slot.code for slot in HEADER_FIELDS))  # <4sBBHIIqq
HEADER_SIZE = HEADER.size  # 32
# The byte offset of each header slot (e.g. "type": 5, to tell a datagram's kind before decoding it).
HEADER_OFFSETS = {
    slot.name: struct.calcsize("<" + "".join(s.code for s in HEADER_FIELDS[:i]))
    for i, slot in enumerate(HEADER_FIELDS)
}


@dataclass(frozen=True)
class Field:
    """One field of a float64 layout: 3 values (roll, pitch, yaw or x, y, z unless ``meaning`` says)."""

    name: str
    unit: str
    meaning: str


@dataclass(frozen=True)
class Layout:
    """A float64 payload: the process that sends it, the one that receives it, and its fields in order.

    The MCAP topic of the layout is ``/sender/type`` (:data:`hil.io.telemetry.TOPICS`)."""

    sender: str
    receiver: str
    fields: tuple[Field, ...]


LAYOUTS: dict[MessageType, Layout] = {
    MessageType.STATE: Layout("plant", "controller", (
        Field("attitude", "rad", "parafoil Euler angles"),
        Field("attitude_rate", "rad/s", "their time derivative"),
        Field("body_rate", "rad/s", "parafoil body rates"),
        Field("substage_attitude", "rad", "substage Euler angles; zeros on the second-order plant"),
        Field("position", "m", "confluence point, NED"),
        Field("velocity", "m/s", "confluence point, NED"),
        Field("disturbance", "N m", "`tau_d` applied by the plant over this step, ground truth"),
        Field("applied_torque", "N m", "what the plant's actuation made of the delivered torque over the "
              "step that ended at this state (brakes: the canopy's moment of the deflections); "
              "zeros at step 0"),
    )),
    MessageType.COMMAND: Layout("controller", "bridge", (
        Field("torque", "N m", "commanded torque `tau`"),
        Field("disturbance_estimate", "N m", "SMDO's `D_hat`"),
        Field("reference", "rad", "`x1d`"),
        Field("reference_rate", "rad/s", "`dx1d/dt`"),
        Field("bound", "rad", "the law's prescribed bound `F(t)` per axis; -1 if the law has none"),
    )),
    MessageType.DELIVERED: Layout("bridge", "plant", (
        Field("delivered", "N m", "`tau_c`, torque on the parafoil"),
        Field("servo_torque", "N m", "what the servos produced before the scheduled fault"),
        Field("efficiency", "", "`eta` per axis"),
        Field("bias", "N m", "`T'_e` per axis"),
        Field("servo_angle", "rad", "servo output angles"),
    )),
    MessageType.TIMING: Layout("plant", "recorder", (
        Field("timing", "us", "lateness, execution time of this step, loop latency of the last reply; "
              "-1 if none"),
        Field("counters", "", "overruns so far, missed frames so far, failsafe active (0/1)"),
        Field("brakes", "", "left and right trailing-edge deflections (0 to 1) held over this step, and "
              "right minus left; zeros on the second-order plant without brake actuation"),
    )),
}  # fmt: skip
# Payload field names of each float64 layout, in wire order; each name is 3 values.
FIELDS: dict[MessageType, tuple[str, ...]] = {
    kind: tuple(f.name for f in layout.fields) for kind, layout in LAYOUTS.items()
}
# The row of each field in its layout's ``values`` (``(n_fields, 3)``).
INDEX: dict[MessageType, dict[str, int]] = {
    kind: {name: row for row, name in enumerate(names)} for kind, names in FIELDS.items()
}
# The same layouts as numpy structured dtypes: one record of named 3-vectors, the wire bytes.
DTYPES: dict[MessageType, np.dtype] = {
    kind: np.dtype([(name, "<f8", (3,)) for name in names]) for kind, names in FIELDS.items()
}
CONTROL_FIELDS = (
    Slot("code", "I", _enumerate(ControlCode)),
    Slot("reserved", "I", "0"),
    Slot("argument", "d", "the code's argument; none of the codes uses one (0)"),
)
CONTROL_PAYLOAD = struct.Struct("<" + "".join(slot.code for slot in CONTROL_FIELDS))  # <IId
CONTROL_ROUTES = (("launcher", "plant"), ("plant", "peers"))


def payload_size(kind: MessageType) -> int:
    if kind == MessageType.CONTROL:
        return CONTROL_PAYLOAD.size
    return DTYPES[kind].itemsize


SIZES = {kind: HEADER_SIZE + payload_size(kind) for kind in MessageType}
_FLOATS = {kind: payload_size(kind) // 8 for kind in FIELDS}  # float64 values of each layout


def payload(kind: MessageType, **fields: ArrayLike) -> np.ndarray:
    """A float layout's ``values`` from its fields by name: ``(n_fields, 3)``, rows in :data:`FIELDS` order.

    Every field of the layout must be given, and no other; each is a 3-vector (a scalar fills all 3)."""
    names = FIELDS[kind]
    values = np.empty((len(names), 3))
    try:
        for row, name in enumerate(names):
            values[row] = fields[name]
    except KeyError:
        pass  # a field is missing: said below
    else:
        if len(fields) == len(names):  # every field, so no other
            return values
    missing = [n for n in names if n not in fields]
    unknown = [n for n in fields if n not in INDEX[kind]]
    raise ValueError(f"{kind.name} payload: missing {missing}, unknown {unknown}")


def named(kind: MessageType, values: np.ndarray) -> np.ndarray:
    """The by-name view of a float layout's ``values``: ``named(kind, values)["attitude"]``.

    A 0-d record of :data:`DTYPES` ``[kind]`` sharing the memory of ``values`` (when it is
    contiguous float64, as decoded and built here): writing a field writes ``values``."""
    return np.ascontiguousarray(values, dtype=float).reshape(-1).view(DTYPES[kind]).reshape(())


class ProtocolError(ValueError):
    """A datagram failed a check; ``reason`` is one of :data:`REJECT_REASONS`."""

    def __init__(self, reason: str, detail: str = "", seq: int | None = None) -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.seq = seq  # the datagram's sequence number, when its header and trailer were intact


@dataclass
class Message:
    kind: MessageType
    seq: int
    step: int
    sim_time_ns: int
    send_time_ns: int
    values: np.ndarray | None = None  # (n_fields, 3) for float layouts, rows in FIELDS order
    code: ControlCode | None = None
    argument: float = 0.0
    source: Address | None = None  # the sender's address, when LinkStats.accept was given it

    def field(self, name: str) -> np.ndarray:
        """One field of a float layout by name (its row of ``values``, a view)."""
        assert self.values is not None, f"{self.kind.name} has no float layout"
        return self.values[INDEX[self.kind][name]]

    @property
    def fields(self) -> np.ndarray:
        """Every field by name: ``message.fields["attitude"]`` (:func:`named`, a view of ``values``)."""
        assert self.values is not None, f"{self.kind.name} has no float layout"
        return named(self.kind, self.values)


def now_ns() -> int:
    return time.time_ns()


def seq_after(a: int, b: int) -> bool:
    """Sequence number ``a`` was sent after ``b`` (uint32, modulo 2**32 as RFC 1982 compares)."""
    return 0 < (a - b) % (1 << 32) < (1 << 31)


class StepOrder:
    """What a received step means, from its step and the sender's sequence number.

    The sender numbers every datagram of a link (``seq``, never reset), and the plant numbers its
    steps (``step``, back to 0 when it is reset). So a datagram sent after the last one used
    (newer ``seq``) with an earlier ``step`` is a plant reset, however many datagrams were lost
    around it, while an older ``seq`` is only reordering, whatever its step. A sender that started
    again (``seq`` 0 at step 0) is a reset too. ``classify`` gives ``"new"``, ``"duplicate"`` (the
    step last used, e.g. a resend), ``"out_of_order"`` or ``"reset"``; ``use`` records the message
    that was used.

    Bound to the receiving ``link`` (:class:`LinkStats`), it follows the link's sequence window: when
    the window re-synchronises to a peer, the order forgets the sequence number it last used (it may
    have been a forger's), and ``use`` tells the link which message was used (its replay window).
    """

    def __init__(self, link: LinkStats | None = None) -> None:
        self.last_step = -1
        self.last_seq: int | None = None
        self.link = link
        self._resyncs = 0

    @staticmethod
    def _restarted(message: Message) -> bool:
        return message.seq == 0 and message.step == 0

    @classmethod
    def supersedes(cls, message: Message, waiting: Message) -> bool:
        """``message`` replaces ``waiting`` (not yet used): a later datagram of another step."""
        return message.step != waiting.step and (
            seq_after(message.seq, waiting.seq) or cls._restarted(message)
        )

    def classify(self, message: Message) -> str:
        if self.link is not None and self.link.resyncs != self._resyncs:
            self._resyncs, self.last_seq = self.link.resyncs, None
        after = self.last_seq is None or seq_after(message.seq, self.last_seq)
        if self.last_step >= 0 and message.step < self.last_step and (after or self._restarted(message)):
            return "reset"
        if message.step == self.last_step:
            return "duplicate"
        if not after or message.step < self.last_step:
            return "out_of_order"
        return "new"

    def use(self, message: Message) -> None:
        self.last_step, self.last_seq = message.step, message.seq
        if self.link is not None:
            self.link.use(message)

    def reset(self) -> None:
        self.last_step = -1


def encode(
    kind: MessageType,
    seq: int,
    step: int,
    sim_time_ns: int,
    values: np.ndarray | None = None,
    code: ControlCode | None = None,
    argument: float = 0.0,
    send_time_ns: int | None = None,
    flags: int = FLAG_CRC,
    key: bytes | None = None,
) -> bytes:
    """One datagram. ``values`` is ``(n_fields, 3)`` (or flat) for the float layouts, as built by
    :func:`payload`, or a record of :data:`DTYPES` ``[kind]`` (:func:`named`).

    By default a CRC-32 trailer is appended (``FLAG_CRC``); a sender that cannot compute one
    (a minimal Simulink model) clears the flag and omits it, and receivers accept both. With a
    ``key``, the flags are ``FLAG_AUTH`` alone: no CRC, and the datagram ends with a 16-byte
    HMAC-SHA256 tag of the header and payload (the tag already detects every corruption the CRC
    would). Receivers also accept ``FLAG_CRC | FLAG_AUTH``: header, payload, CRC, then the tag of
    all three. ``docs/protocol.md`` shows each layout byte by byte.
    """
    if key is not None:
        flags = FLAG_AUTH
    header = _pack_header(
        MAGIC,
        VERSION,
        kind,
        flags,
        seq & 0xFFFFFFFF,
        step & 0xFFFFFFFF,
        sim_time_ns,
        now_ns() if send_time_ns is None else send_time_ns,
    )
    if kind == _CONTROL:
        assert code is not None, "a CONTROL datagram needs a code"
        body = header + CONTROL_PAYLOAD.pack(code, 0, argument)
    else:
        try:  # C order: its bytes are the rows in order, whatever its shape ((n_fields, 3) or flat)
            flat = np.ascontiguousarray(values, dtype=_F8)
        except TypeError:  # a record (named()): its floats, if it is one of this layout
            if getattr(values, "dtype", None) != DTYPES[kind]:
                got = getattr(values, "dtype", type(values))
                raise ValueError(f"{kind.name} needs a record of {DTYPES[kind]}, got {got}") from None
            flat = np.ascontiguousarray(values).reshape(-1).view("<f8")
        if flat.size != _FLOATS[kind]:
            raise ValueError(f"{kind.name} needs {_FLOATS[kind]} values, got {flat.size}")
        body = header + flat.tobytes()
    if flags & FLAG_CRC:
        body += _pack_crc(_crc32(body))
    if flags & FLAG_AUTH:
        assert key is not None, "FLAG_AUTH needs a key"
        body += hmac.new(key, body, hashlib.sha256).digest()[:TAG_SIZE]
    return body


def decode(data: bytes, expect: set[MessageType] | None = None, key: bytes | None = None) -> Message:
    """Check and decode one datagram, or raise :class:`ProtocolError`.

    The checks run in the order of :data:`CHECKS` (the first that fails names the reason). With a
    ``key``, only datagrams with a valid HMAC tag pass (``unauthenticated``, ``auth``); a CRC, if
    the datagram has one, is checked before the tag, so a wrong CRC is a ``checksum`` reject and a
    wrong key or a tag over the wrong bytes an ``auth`` one.
    """
    size = len(data)
    if size < HEADER_SIZE:
        raise ProtocolError("size", f"{size} bytes, header needs {HEADER_SIZE}")
    magic, version, number, flags, seq, step, sim_ns, send_ns = _unpack_header(data)
    if magic != MAGIC:
        raise ProtocolError("magic", repr(magic))
    if version != VERSION:
        raise ProtocolError("version", str(version))
    kind = _TYPES.get(number)  # a dict, not MessageType(number): no enum construction per datagram
    if kind is None:
        raise ProtocolError("type", str(number))
    if expect is not None and kind not in expect:
        raise ProtocolError("type", f"{kind.name} not accepted here")
    crc_end = SIZES[kind] + (4 if flags & FLAG_CRC else 0)
    expected = crc_end + (TAG_SIZE if flags & FLAG_AUTH else 0)
    if size != expected:
        raise ProtocolError("size", f"{kind.name} is {expected} bytes, got {size}")
    if key is not None and not flags & FLAG_AUTH:
        raise ProtocolError("unauthenticated", "a key is configured and the datagram has no tag (flag bit 1)")
    if flags & FLAG_CRC and _unpack_crc(data, crc_end - 4)[0] != _crc32(data[: crc_end - 4]):
        raise ProtocolError("checksum", "CRC-32 mismatch")
    if key is not None:
        tag = hmac.new(key, data[:crc_end], hashlib.sha256).digest()[:TAG_SIZE]
        if not hmac.compare_digest(tag, data[crc_end:]):
            raise ProtocolError("auth", "HMAC tag mismatch")
    if kind is _CONTROL:
        code, _reserved, argument = CONTROL_PAYLOAD.unpack_from(data, HEADER_SIZE)
        control = _CODES.get(code)
        if control is None:
            raise ProtocolError("code", str(code))
        if not math.isfinite(argument):
            raise ProtocolError("nonfinite", "control argument")
        return Message(kind, seq, step, sim_ns, send_ns, code=control, argument=argument)
    if not finite(_PAYLOAD_FLOATS[kind](data, HEADER_SIZE)):
        raise ProtocolError("nonfinite", kind.name, seq)
    # writable values of their own, over a copy of the datagram (the compiled kernels downstream
    # are typed for writable arrays): one allocation, no numpy temporaries
    values = np.ndarray(_SHAPES[kind], _F8, bytearray(data), HEADER_SIZE)
    return Message(kind, seq, step, sim_ns, send_ns, values=values)


def finite(values: tuple[float, ...]) -> bool:
    """Whether every value is finite. Their sum is finite when they all are (a NaN or an infinity
    makes any sum of floats NaN or infinite), so one sum decides the common case; only a sum that
    overflowed from finite values needs the look at each."""
    return _isfinite(sum(values)) or all(map(_isfinite, values))


_pack_header = HEADER.pack
_unpack_header = HEADER.unpack_from
_pack_crc = CRC.pack
_unpack_crc = CRC.unpack_from
_crc32 = zlib.crc32
_isfinite = math.isfinite
_F8 = np.dtype("<f8")
# each float layout's payload as one struct (its floats in wire order) and its (n_fields, 3) shape
_PAYLOAD_FLOATS = {kind: struct.Struct(f"<{n}d").unpack_from for kind, n in _FLOATS.items()}
_SHAPES = {kind: (n // 3, 3) for kind, n in _FLOATS.items()}
_TYPES: dict[int, MessageType] = {int(kind): kind for kind in MessageType}
_CONTROL = MessageType.CONTROL
_CODES: dict[int, ControlCode] = {int(code): code for code in ControlCode}


# Every check a received datagram goes through, in the order they run: the first that fails names
# the reason it is rejected (LinkStats.rejected, REJECT_REASONS). Endpoint's rate limit comes before
# them all (counted apart, as rate_limited); docs/protocol.md lists them (hil.io.protocol_doc).
CHECKS: tuple[tuple[str, str], ...] = (
    ("size", "at least the 32-byte header"),
    ("magic", "`PFHL`"),
    ("version", f"{VERSION}"),
    ("type", "a known type, and one accepted on this port (a STATE sent to the plant is a `type` reject)"),
    ("size", "exactly the size of its type, plus 4 with flag bit 0 (CRC) and 16 with flag bit 1 (tag)"),
    ("unauthenticated", "with a key: flag bit 1 is set (the datagram carries a tag)"),
    ("checksum", "with flag bit 0: the CRC-32 matches the header and payload"),
    ("auth", "with a key: the tag is the HMAC-SHA256 (first 16 bytes) of every byte before it"),
    ("code", "CONTROL: a known control code"),
    ("nonfinite", "every float of the payload (or the CONTROL argument) is finite"),
    # the receiver's checks (LinkStats.accept), after decode's
    ("control_sender", "CONTROL without a key: from the address given by `--control-from`"),
    ("unsent_step", "a reply: for a step whose STATE the plant has sent"),
    ("implausible", "a STATE at the controller: a measurement inside the physical envelope"),
    (
        "replay",
        "with a key: not the same (seq, send time) again, and a send time at most "
        f"{REPLAY_WINDOW_NS / 1e9:g} s behind the newest datagram the receiver used",
    ),
    ("future", "with a key: a send time at most 1 s ahead of the newest used one plus the time since"),
    ("sequence", f"a `seq` within {SEQ_WINDOW} of the newest taken (else held until its sender confirms it)"),
)
# Why a datagram is rejected (LinkStats.rejected), in the order the checks run: decode's, then the
# receiver's (sender, step, windows). docs/protocol.md and docs/security.md list them from here.
REJECTS = {
    "size": "shorter than the header, or not exactly the size of its type (with its trailers)",
    "magic": "not `PFHL`",
    "version": "not this protocol version",
    "type": "an unknown type, or one not accepted on this port (a STATE sent to the plant)",
    "unauthenticated": "with a key: the datagram has no tag",
    "checksum": "the CRC-32 does not match",
    "auth": "with a key: the HMAC tag does not match",
    "code": "CONTROL: an unknown control code",
    "nonfinite": "a value is NaN or infinite",
    "control_sender": "CONTROL without a key, from an address other than the one given by `--control-from` "
    "(`hil run`: the launcher's, and the plant's for its peers)",
    "unsent_step": "a reply for a step whose STATE the plant has not sent yet",
    "implausible": "STATE at the controller: a measurement outside the physical envelope (non-finite, an "
    "attitude or rate no body reaches; docs/integrity.md)",
    "replay": "with a key: the same (seq, send time) again, or a send time more than 1 s behind the newest "
    "datagram the receiver used",
    "future": "with a key: a send time more than 1 s ahead of the newest used one plus the time since; "
    "held until its sender confirms it",
    "sequence": f"a `seq` more than {SEQ_WINDOW} from the newest taken; held until its sender confirms it",
}
REJECT_REASONS = tuple(REJECTS)
# The windows' reasons: a valid datagram refused because of where its sender's window is. A source
# refused for these longer than the peer timeout, with none of its datagrams used, is locked out.
WINDOW_REASONS = ("replay", "future", "sequence")
# Why a valid datagram is not used (LinkStats.discarded).
DISCARDS = {
    "stale": "a newer state was already waiting, and the controller always uses the freshest",
    "duplicate": "the same step again. The receiver resends its last reply, because in lockstep that "
    "means the reply was lost",
    "out_of_order": "older than the last step used",
}
DISCARD_REASONS = tuple(DISCARDS)
# What the receiving end of a link counts (the LinkStats attributes, and LinkStats.as_dict keys).
RECEIVER_COUNTERS = {
    "received": "data datagrams that passed every check",
    "control": "control datagrams that passed every check",
    "rejected": "failed a check, by reason: " + ", ".join(f"`{r}`" for r in REJECT_REASONS),
    "discarded": "valid but not used, by reason: " + ", ".join(f"`{r}`" for r in DISCARD_REASONS),
    "lost": "never arrived: gaps in the sender's sequence numbers (a datagram rejected after its header "
    "and trailer checked out is not a gap)",
    "resynchronised": "times a window moved to where its sender confirmed it was "
    "(event `peer_resynchronised`)",
    "sent": "datagrams sent on the link, filled in by the sending side when the stats are merged",
}
# A link as the run reports it (the run summary's ``links``, the MCAP's ``/links`` LinkStats):
# the receiver's counters with the sender's count, and percentiles of the one-way transit.
LINK_COUNTERS = {
    "sent": "datagrams the sender sent",
    "received": "arrived and passed every check",
    "lost": "never arrived: gaps in the sequence numbers, and the ones sent after the last one received "
    "(`lost_at_end`: lost, or in flight when the receiver stopped)",
    "rejected": "arrived and failed a check (`rejected_by_reason`)",
    "discarded": "arrived valid and not used (`discarded_by_reason`: stale, duplicate, out of order)",
}
LINK_TRANSIT = ("p50", "p99")  # percentiles of the one-way transit (us)


def seq_distance(a: int, b: int) -> int:
    """How far sequence number ``a`` is after ``b`` (negative: before), modulo 2**32 (RFC 1982)."""
    d = (a - b) % (1 << 32)
    return d - (1 << 32) if d >= 1 << 31 else d


class Confirmations:
    """Far-off positions of a window, held per source until one is confirmed.

    A datagram far from a window (its sequence number, or with a key its send time) is not taken: it
    starts or extends its source's candidate track. When one source has sent :data:`RESYNC_AFTER`
    consistent datagrams in a row (each a plausible successor of the one before) and the window has
    taken nothing in the meantime, the window moves there: the peer re-synchronised (it restarted,
    or the receiver's socket overflowed in a stall). So one datagram never moves a window, and a
    forger never captures the window of a peer that is still sending. At most ``capacity`` sources
    are followed; the least recent is forgotten.
    """

    def __init__(self, needed: int = RESYNC_AFTER, capacity: int = MAX_CANDIDATES) -> None:
        self.needed, self.capacity = needed, capacity
        self.tracks: OrderedDict[Address | None, tuple[int, int, int]] = OrderedDict()

    def offer(
        self, source: Address | None, value: int, moves: int, successor: Callable[[int, int], bool]
    ) -> bool:
        """Hold ``value`` from ``source`` (``moves``: what the window has taken so far); True when
        this value confirms its track, and the window should move to it."""
        track = self.tracks.pop(source, None)
        count = 1
        if track is not None and track[2] == moves and successor(track[0], value):
            count = track[1] + 1
        if count >= self.needed:
            self.tracks.clear()
            return True
        self.tracks[source] = (value, count, moves)
        while len(self.tracks) > self.capacity:
            self.tracks.popitem(last=False)
        return False


_MASK = (1 << SEQ_WINDOW) - 1


class SequenceWindow:
    """The sequence numbers of one sender on one link, and the gaps among them (``lost``).

    A datagram is taken when its ``seq`` is at most :data:`SEQ_WINDOW` after the newest taken, or
    less than that before it (reordering); any other is held by :class:`Confirmations`. A bitmask
    of the last :data:`SEQ_WINDOW` numbers counts each gap once and a late arrival back out of it,
    so a jump never counts as loss and ``lost`` stays the number of datagrams that never arrived.
    """

    def __init__(self) -> None:
        self.newest: int | None = None
        self.mask = 0  # bit i: number ``newest - i`` arrived (or needs no accounting)
        self.noted: set[int] = set()  # numbers ahead of ``newest`` that arrived and were rejected
        self.lost = 0
        self.moves = 0
        self.resyncs = 0
        self.source: Address | None = None  # the sender of ``newest``
        self.confirmations = Confirmations()

    def check(self, seq: int, source: Address | None) -> str:
        """``"take"``, ``"resync"`` (take it, the window moves there) or ``"far"`` (held)."""
        if self.newest is None or -SEQ_WINDOW < seq_distance(seq, self.newest) <= SEQ_WINDOW:
            return "take"

        def successor(previous: int, value: int) -> bool:
            return 0 < seq_distance(value, previous) <= SEQ_WINDOW

        return "resync" if self.confirmations.offer(source, seq, self.moves, successor) else "far"

    def take(self, seq: int, source: Address | None = None, resync: bool = False) -> None:
        self.moves += 1
        if self.newest is not None and resync and source == self.source:
            # the same sender jumped ahead (the receiver's socket overflowed): the numbers in between
            # that were not its confirming datagrams never arrived. From another source (a restart,
            # or a forger that held the window) the jump says nothing about loss.
            self.lost += max(0, seq_distance(seq, self.newest) - RESYNC_AFTER)
        if self.newest is None or resync:
            self.resyncs += resync
            self.newest, self.mask, self.noted, self.source = seq, _MASK, set(), source
            return
        d = seq_distance(seq, self.newest)
        if d == 1 and not self.noted:  # the next number, nothing held: the common case, at once
            self.mask = ((self.mask << 1) | 1) & _MASK
            self.newest, self.source = seq, source
            return
        if d <= 0:
            self._arrived(-d)
            return
        between = [n for n in self.noted if seq_distance(seq, n) > 0]
        self.lost += d - 1 - len(between)
        self.mask = ((self.mask << d) | 1) & _MASK
        for n in between:
            if seq_distance(seq, n) < SEQ_WINDOW:
                self.mask |= 1 << seq_distance(seq, n)
        self.noted = {n for n in self.noted if seq_distance(n, seq) > 0}
        self.newest, self.source = seq, source

    def note(self, seq: int, source: Address | None = None) -> None:
        """A datagram with this number arrived and was rejected after its integrity checks: it is not
        a gap. From the sender of the newest one it moves the window too: that sender used the
        number (a real peer whose replies are refused must not fall behind its own window); from
        any other source it moves nothing."""
        if self.newest is None:
            return
        d = seq_distance(seq, self.newest)
        if 0 < d <= SEQ_WINDOW and source is not None and source == self.source:
            self.take(seq, source)
        elif 0 < d <= SEQ_WINDOW and len(self.noted) < SEQ_WINDOW:
            self.noted.add(seq)
        elif -SEQ_WINDOW < d <= 0:
            self._arrived(-d)

    def _arrived(self, back: int) -> None:
        bit = 1 << back
        if not self.mask & bit:
            self.mask |= bit
            self.lost = max(0, self.lost - 1)


class TimeWindow:
    """With a key, the send times of one sender's datagrams of one type: the replay window.

    A replay is the same (seq, send time) again, or a send time more than :data:`REPLAY_WINDOW_NS`
    behind the newest datagram the receiver *used* (``use``): a datagram it discarded, or rejected,
    never moves the window. A send time more than the window ahead of where the sender's clock has
    got to (the newest used, plus the receiver's time since) is held as ``future`` until its sender
    confirms it (:class:`Confirmations`): a peer whose clock stepped forward, never one datagram.
    """

    def __init__(self) -> None:
        self.newest: int | None = None
        self.newest_at = 0  # monotonic receive time (ns) of the newest used
        self.seen: set[tuple[int, int]] = set()
        self.order: deque[tuple[int, int]] = deque()
        self.moves = 0
        self.confirmations = Confirmations()

    def check(self, message: Message, source: Address | None, now_ns: int) -> str:
        """``"take"``, ``"resync"``, ``"replay"`` or ``"future"``."""
        t = message.send_time_ns
        if (message.seq, t) in self.seen or (self.newest is not None and t < self.newest - REPLAY_WINDOW_NS):
            return "replay"
        if self.newest is None or t <= self.newest + (now_ns - self.newest_at) + REPLAY_WINDOW_NS:
            return "take"

        def successor(previous: int, value: int) -> bool:
            return previous <= value <= previous + REPLAY_WINDOW_NS

        return "resync" if self.confirmations.offer(source, t, self.moves, successor) else "future"

    def record(self, message: Message) -> None:
        """An accepted datagram: its exact (seq, send time) is never accepted again."""
        stamp = (message.seq, message.send_time_ns)
        self.seen.add(stamp)
        self.order.append(stamp)
        if len(self.order) > 4096:
            self.seen.discard(self.order.popleft())

    def use(self, message: Message, now_ns: int, move: bool = False) -> None:
        """The receiver used ``message`` (``move``: the window re-synchronised to it)."""
        self.moves += 1
        if move or self.newest is None or message.send_time_ns > self.newest:
            self.newest, self.newest_at = message.send_time_ns, now_ns


@dataclass
class LinkStats:
    """The receiving end of a link: its checks after decoding, its windows, and its counters
    (:data:`RECEIVER_COUNTERS`: ``rejected`` by :data:`REJECT_REASONS`, ``discarded`` by
    :data:`DISCARD_REASONS`).

    The receiver's checks, after :func:`decode`'s: a CONTROL datagram's sender (``control_from``,
    without a key), a reply's step (``max_step``: the plant raises it as it sends each STATE), the
    replay window (:class:`TimeWindow`, with a key) and the sequence window
    (:class:`SequenceWindow`). Nothing rejected moves a window. A source whose valid datagrams the
    windows refuse (:data:`WINDOW_REASONS`) for longer than ``lockout_ns`` while they keep
    arriving, none of them used meanwhile, is reported once as ``peer_locked_out`` (``on_peer``).
    """

    name: str
    sent: int = 0  # filled in by the sending side when the stats are merged
    received: int = 0
    control: int = 0
    rejected: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REJECT_REASONS, 0))
    discarded: dict[str, int] = field(default_factory=lambda: dict.fromkeys(DISCARD_REASONS, 0))
    # one-way transit (receive wall clock - header send time), ns; meaningful on one host or
    # with synchronised clocks. A ring of the last ``transit_capacity`` datagrams: memory stays
    # flat on long runs (a growing list cost 22 MB in a 10-minute soak).
    transit_capacity: int = 1 << 16
    key: bytes | None = None  # with a key: authenticated datagrams only, and the replay window
    # The "fields received" diagnostic: the first datagram accepted from each source, and the
    # first rejection of each reason from each source, are reported once to ``on_peer(kind, info)``
    # (``kind`` peer_connected or peer_rejected), so a new sender (a Simulink target) sees at once
    # whether its layout is understood, and why not. At most MAX_PEERS sources are followed. The
    # windows report peer_resynchronised and peer_locked_out the same way.
    on_peer: Callable[[str, dict], None] | None = None
    control_from: frozenset[Address] | None = None  # who may send CONTROL without a key (None: anyone)
    max_step: int | None = None  # the last step whose STATE was sent (None: no bound)
    lockout_ns: int = LOCKOUT_NS
    peers: dict = field(default_factory=dict)  # (host, port) -> the peer_connected info
    _transit: np.ndarray = field(default_factory=lambda: np.zeros(0))
    _transit_count: int = 0
    _rejections_seen: set = field(default_factory=set)  # (source, reason)
    _sim_time_s: float = 0.0  # the link's simulated time: the last accepted datagram's
    _sequence: SequenceWindow = field(default_factory=SequenceWindow)
    _times: dict = field(default_factory=dict)  # MessageType -> TimeWindow (with a key)
    _time_resyncs: int = 0
    # per source whose valid datagrams a window refuses: [first refusal (monotonic ns), refusals,
    # reported]; cleared when one of its datagrams is used; at most MAX_CANDIDATES sources
    _refusals: OrderedDict = field(default_factory=OrderedDict)
    # the receiving endpoint's set of peers (sources whose datagrams were used), shared by its links;
    # the endpoint never rate-limits them. At most MAX_CANDIDATES are added.
    trusted: set | None = None

    @property
    def lost(self) -> int:
        return self._sequence.lost

    @property
    def resyncs(self) -> int:
        """How often the sequence window re-synchronised (:class:`StepOrder` follows it)."""
        return self._sequence.resyncs

    @property
    def resynchronised(self) -> int:
        """How often a window (sequence, or with a key the replay window) re-synchronised."""
        return self._sequence.resyncs + self._time_resyncs

    @property
    def last_seq(self) -> int | None:
        return self._sequence.newest

    def accept(self, data: bytes, expect: set[MessageType], source: Address | None = None) -> Message | None:
        """Decode, check, count, and return the message, or ``None`` if it was rejected.

        ``source`` (the sender's address) feeds the sender check of CONTROL, the windows'
        candidates and the first-contact diagnostic (``on_peer``)."""
        try:
            message = decode(data, expect, self.key)
        except ProtocolError as exc:
            if exc.seq is not None:  # header and trailer intact: its number arrived, not a gap
                self._sequence.note(exc.seq)  # a damaged datagram moves nothing
            self._reject(exc.reason, str(exc), source, len(data))
            return None
        now = time.monotonic_ns() if self.key is not None else 0  # the replay window's clock
        control = message.kind is _CONTROL
        reason, resync_time, resync_seq = self._check(message, source, control, now)
        if reason is not None:
            if reason in ("unsent_step", "future") and not control:
                self._sequence.note(message.seq, source)
            self._reject(reason, REJECTS[reason], source, len(data))
            return None
        self._sim_time_s = message.sim_time_ns / 1e9
        message.source = source
        if self.key is not None:
            window = self._times[message.kind]
            window.record(message)
            if resync_time:
                window.use(message, now, move=True)
        if resync_time:
            self._time_resyncs += 1
            self._resynchronised(source, "time", message)
        if source is not None and source not in self.peers:
            self._first_contact(source, message, len(data))
        if control:
            self.control += 1
            self.use(message)  # obeyed as it is accepted: its sender is a peer
            return message
        self.received += 1
        if self._transit.size == 0:
            self._transit = np.zeros(self.transit_capacity)
        self._transit[self._transit_count % self.transit_capacity] = time.time_ns() - message.send_time_ns
        self._transit_count += 1
        self._sequence.take(message.seq, source, resync_seq)
        if resync_seq:
            self._resynchronised(source, "sequence", message)
        return message

    def _check(
        self, message: Message, source: Address | None, control: bool, now: int
    ) -> tuple[str | None, bool, bool]:
        """The receiver's checks, in order: (the reason it fails, or None; whether the replay window,
        and the sequence window, move to it). Only candidate tracks change here."""
        if control and self.control_from is not None and self.key is None and source not in self.control_from:
            return "control_sender", False, False
        if not control and self.max_step is not None and message.step > self.max_step:
            return "unsent_step", False, False
        resync_time = False
        if self.key is not None:
            verdict = self._times.setdefault(message.kind, TimeWindow()).check(message, source, now)
            if verdict in ("replay", "future"):
                return verdict, False, False
            resync_time = verdict == "resync"
        resync_seq = False
        if not control:
            verdict = self._sequence.check(message.seq, source)
            if verdict == "far":
                return "sequence", False, False
            resync_seq = verdict == "resync"
        return None, resync_time, resync_seq

    def use(self, message: Message) -> None:
        """The receiver used ``message`` (applied, controlled, recorded): its replay window may move,
        and its sender is not locked out."""
        if self.key is not None and message.kind in self._times:
            self._times[message.kind].use(message, time.monotonic_ns())
        if self._refusals:
            self._refusals.pop(message.source, None)
        trusted = self.trusted
        if trusted is not None and message.source is not None and message.source not in trusted:
            if len(trusted) < MAX_CANDIDATES:
                trusted.add(message.source)

    def refuse(self, message: Message, reason: str, detail: str) -> None:
        """The receiver refuses what a valid datagram says (``implausible``: a measurement no body
        can give): rejected, never used, never answered; its number arrived (not a gap), and it
        moves no window."""
        self._sequence.note(message.seq, message.source)
        self._reject(reason, detail, message.source, 0)

    def discard(self, reason: str) -> None:
        """A valid datagram the receiver does not use (:data:`DISCARDS`)."""
        self.discarded[reason] += 1

    def _reject(self, reason: str, detail: str, source: Address | None, size: int) -> None:
        self.rejected[reason] += 1
        if reason in WINDOW_REASONS:
            self._refused(source)
        if source is not None:
            self._first_rejection(source, reason, detail, size)

    def _refused(self, source: Address | None) -> None:
        """A window refused a valid datagram of ``source``: refused for longer than ``lockout_ns``
        with none of its datagrams used meanwhile, the source is locked out (reported once)."""
        now = time.monotonic_ns()
        entry = self._refusals.get(source)
        if entry is None:
            self._refusals[source] = [now, 1, False]
            while len(self._refusals) > MAX_CANDIDATES:
                self._refusals.popitem(last=False)
            return
        entry[1] += 1
        if entry[2] or now - entry[0] <= self.lockout_ns:
            return
        entry[2] = True
        if self.on_peer is not None:
            info = {
                "link": self.name,
                "from": f"{source[0]}:{source[1]}" if source is not None else None,
                "refused_for_ms": (now - entry[0]) / 1e6,
                "refused": entry[1],
                "rejected_by_reason": {r: self.rejected[r] for r in WINDOW_REASONS if self.rejected[r]},
            }
            self.on_peer("peer_locked_out", {**info, "sim_time_s": self._sim_time_s})

    def _resynchronised(self, source: Address | None, window: str, message: Message) -> None:
        if self.on_peer is not None:
            where = f"{source[0]}:{source[1]}" if source is not None else None
            info = {
                "link": self.name,
                "window": window,
                "from": where,
                "seq": message.seq,
                "step": message.step,
            }
            self.on_peer("peer_resynchronised", {**info, "sim_time_s": self._sim_time_s})

    def _first_contact(self, source: Address, message: Message, size: int) -> None:
        if source in self.peers or len(self.peers) >= MAX_PEERS:  # the hot path: one dict lookup
            return
        where = f"{source[0]}:{source[1]}"
        info = {
            "link": self.name,
            "from": where,
            "type": message.kind.name,
            "bytes": size,
            "fields": list(FIELDS.get(message.kind, ())),
            "authenticated": self.key is not None,
            "seq": message.seq,
            "step": message.step,
        }
        self.peers[source] = info
        if self.on_peer is not None:
            self.on_peer("peer_connected", {**info, "sim_time_s": self._sim_time_s})

    def _first_rejection(self, source: Address, reason: str, detail: str, size: int) -> None:
        key = (source, reason)
        if key in self._rejections_seen or len(self._rejections_seen) >= MAX_PEERS * 4:
            return
        self._rejections_seen.add(key)
        where = f"{source[0]}:{source[1]}"
        if self.on_peer is not None:
            info = {"link": self.name, "from": where, "reason": reason, "detail": detail, "bytes": size}
            self.on_peer("peer_rejected", {**info, "sim_time_s": self._sim_time_s})

    def transit_us(self) -> np.ndarray:
        return self._transit[: min(self._transit_count, self.transit_capacity)] / 1e3

    def as_dict(self) -> dict:
        transit = self.transit_us()
        return {
            "transit_us": {
                "p50": float(np.percentile(transit, 50)) if transit.size else None,
                "p99": float(np.percentile(transit, 99)) if transit.size else None,
                "max": float(transit.max()) if transit.size else None,
            },
            "sent": self.sent,
            "received": self.received,
            "control": self.control,
            "rejected": sum(self.rejected.values()),
            "rejected_by_reason": dict(self.rejected),
            "discarded": sum(self.discarded.values()),
            "discarded_by_reason": dict(self.discarded),
            "lost": self.lost,
            "resynchronised": self.resynchronised,
            "last_seq": self.last_seq,
            "peers": list(self.peers.values()),
        }
