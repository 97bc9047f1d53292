"""MAVLink plumbing shared by the servo bridge's ``mavlink`` backend, the vehicle stand-in and
``hil vehicle``.

MAVLink 2 with the ardupilotmega dialect (``MAVLINK20=1`` is set before pymavlink is imported).

- **Signing.** A key file holds the 32-byte secret key, either as 64 hex characters or as a
  passphrase whose SHA-256 is the key (the MAVProxy convention). With a key, outgoing messages
  are signed and unsigned incoming messages are refused and counted (pymavlink's ``reject_count``),
  except on a link that accepts unsigned messages (``allow_unsigned``: ArduPilot's channel 0).
- **pymavlink's own output.** pymavlink prints on stdout (``EOF on TCP socket`` on every read of a
  closed socket: 225 kB in 4 s). A process whose stdout is a pipe nobody reads then blocks. Every
  ``print`` of ``pymavlink.mavutil`` goes to :func:`_pymavlink_said` instead: counted, the first few
  logged, never written to stdout.
- **A link that survives** (:class:`VehicleLink`): TCP, UDP and serial. A lost socket (EOF, reset,
  a serial device gone) is reported, never raised; the link reopens by itself. It can forward the
  vehicle's traffic to a ground station and back (``forward_to``).
"""

from __future__ import annotations

import logging
import os
import socket
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil

mavutil.set_dialect("ardupilotmega")
mavlink = mavutil.mavlink

_log = logging.getLogger("hil.mavlink")
PYMAVLINK_SAID = {"lines": 0}


def _pymavlink_said(*args, **kwargs) -> None:
    """pymavlink's prints: counted, the first ten logged, never on stdout."""
    PYMAVLINK_SAID["lines"] += 1
    if PYMAVLINK_SAID["lines"] <= 10:
        _log.info("pymavlink: %s", " ".join(str(a) for a in args))


mavutil.print = _pymavlink_said  # type: ignore[attr-defined]  # shadows the builtin for mavutil only


def connect(
    device: str,
    source_system: int,
    source_component: int,
    baud: int = 115200,
    key: bytes | None = None,
    allow_unsigned: bool = False,
):
    """A pymavlink connection (``udpin:``, ``udpout:``, ``tcp:``, ``tcpin:`` or a serial device).

    A TCP connect is tried once (pymavlink would retry six times, one second apart)."""
    extra = {"retries": 0} if device.startswith("tcp:") else {}
    previous = socket.getdefaulttimeout()
    socket.setdefaulttimeout(1.0)  # a TCP connect to a host that does not answer
    try:
        conn = mavutil.mavlink_connection(
            device,
            source_system=source_system,
            source_component=source_component,
            baud=baud,
            dialect="ardupilotmega",
            **extra,
        )
    finally:
        socket.setdefaulttimeout(previous)
    if key is not None:
        # refused messages are counted (reject_count), not silent
        conn.setup_signing(
            key, sign_outgoing=True, allow_unsigned_callback=lambda mav, msg_id: allow_unsigned
        )
    return conn


def signing_counts(conn) -> dict[str, int]:
    s = conn.mav.signing
    # rejected: unsigned or badly signed messages refused; bad: those with a wrong signature
    return {"good": s.goodsig_count, "bad": s.badsig_count, "rejected": s.reject_count}


def is_signed(msg) -> bool:
    """Whether a message carried a signature (verified or not: pymavlink's ``_signed`` is only set
    when it checked the signature with its own key)."""
    header = getattr(msg, "_header", None)
    return bool(header is not None and header.incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED)


def drain(conn, limit: int = 1000):
    """Every message waiting on the connection (non-blocking). A closed TCP socket raises
    :class:`ConnectionError` (pymavlink would print and return nothing, for ever)."""
    out = []
    tcp = isinstance(conn, mavutil.mavtcp)
    for _ in range(limit):
        if isinstance(conn, mavutil.mavtcpin) and conn.port is not None:
            if not _tcpin_read(conn, out):
                break
            continue
        if tcp:
            try:
                data = conn.port.recv(65536)
            except BlockingIOError:
                break
            if not data:
                raise ConnectionError("EOF on the TCP link (the vehicle closed it)")
            msgs = conn.mav.parse_buffer(data) or []
            out.extend(m for m in msgs if m.get_type() != "BAD_DATA")
            continue
        msg = conn.recv_msg()
        if msg is None:
            break
        if msg.get_type() != "BAD_DATA":
            out.append(msg)
    return out


def _tcpin_read(conn, out: list) -> bool:
    """A listening TCP link (``tcpin:``): read its client; at the client's EOF or reset, listen for the
    next one (pymavlink would read the closed socket for ever)."""
    try:
        data = conn.port.recv(65536)
    except BlockingIOError:
        return False
    except OSError:
        data = b""
    if not data:
        conn.port.close()
        conn.port, conn.fd = None, conn.listen.fileno()
        return False
    out.extend(m for m in conn.mav.parse_buffer(data) or [] if m.get_type() != "BAD_DATA")
    return True


def readable(conn):
    """What to wait on with select: the connection's current descriptor."""
    return getattr(conn, "fd", None) or conn.port


class VehicleLink:
    """A MAVLink link to one vehicle that survives the vehicle: ``poll()`` returns the messages
    from the configured system and component only (others are counted as ``foreign``), and reports
    a lost socket as ``down`` instead of raising; it then reopens it every ``retry_s``.

    ``mav`` is the pymavlink sender (writes on a dead socket are swallowed by pymavlink)."""

    def __init__(
        self,
        device: str,
        system: int,
        component: int,
        baud: int = 115200,
        key: bytes | None = None,
        retry_s: float = 0.1,
    ) -> None:
        self.device, self.system, self.component, self.baud, self.key = device, system, component, baud, key
        self.retry_s = retry_s
        self.foreign = 0
        self.reconnects = 0
        self.ground_station = None
        self.forwarded: dict[str, int] = {}
        self.down_reason: str | None = None
        self.last_try = 0.0
        self.conn = connect(device, 255, 190, baud=baud, key=key)
        self.counts = {"good": 0, "bad": 0, "rejected": 0}

    @property
    def mav(self):
        return self.conn.mav

    @property
    def up(self) -> bool:
        return self.down_reason is None

    def signing(self) -> dict[str, int]:
        now = signing_counts(self.conn)
        return {k: self.counts[k] + now[k] for k in now}

    def _lost(self, reason: str) -> None:
        self.down_reason = reason
        for k, v in signing_counts(self.conn).items():
            self.counts[k] += v
        try:
            self.conn.close()
        except OSError:
            pass
        self.last_try = time.monotonic()

    def _reopen(self) -> None:
        now = time.monotonic()
        if now - self.last_try < self.retry_s:
            return
        self.last_try = now
        try:
            conn = connect(self.device, 255, 190, baud=self.baud, key=self.key)
        except (OSError, ValueError):  # refused, not there yet, a serial device still gone
            return
        self.conn, self.down_reason = conn, None
        self.reconnects += 1

    def poll(self) -> list:
        """The vehicle's messages waiting on the link (non-blocking)."""
        if not self.up:
            self._reopen()
            if not self.up:
                return []
        try:
            msgs = drain(self.conn)
        except OSError as exc:  # ConnectionError (EOF, reset), a serial device unplugged
            self._lost(f"{type(exc).__name__}: {exc}")
            return []
        if self.ground_station is not None:
            self._forward(msgs)
        mine = [
            m for m in msgs if m.get_srcSystem() == self.system and m.get_srcComponent() == self.component
        ]
        self.foreign += len(msgs) - len(mine)
        return mine

    def forward_to(self, url: str) -> None:
        """Forward every message of the vehicle link to a ground station at ``url`` (its bytes as they
        came, signature included), and every message of the ground station to the vehicle: a
        pilot's ground station sees the vehicle during a run. A ground station that goes away is
        counted, never an error."""
        self.ground_station = connect(url, 255, 191)
        self.forwarded = {"to_ground_station": 0, "to_vehicle": 0, "errors": 0}

    def _forward(self, msgs: list) -> None:
        gcs = self.ground_station
        try:
            for m in msgs:
                gcs.write(m.get_msgbuf())
            self.forwarded["to_ground_station"] += len(msgs)
            back = drain(gcs, limit=100)
            for m in back:
                self.conn.write(m.get_msgbuf())
            self.forwarded["to_vehicle"] += len(back)
        except OSError:
            self.forwarded["errors"] += 1

    def wait(self, timeout_s: float) -> None:
        """Sleep until the link is readable or ``timeout_s`` passed."""
        import select

        if not self.up or timeout_s <= 0:
            time.sleep(max(0.0, min(timeout_s, self.retry_s)))
            return
        try:
            select.select([readable(self.conn)], [], [], timeout_s)
        except (OSError, ValueError, TypeError):
            time.sleep(timeout_s)

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass
