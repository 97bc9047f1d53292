"""MAVLink plumbing shared by the servo bridge's ``mavlink`` backend and the vehicle stand-in.

MAVLink 2 with the ardupilotmega dialect (``MAVLINK20=1`` is set before pymavlink is imported).
Signing: a key file holds the 32-byte secret key, either as 64 hex characters or as a passphrase
whose SHA-256 is the key (the MAVProxy convention). With a key, outgoing messages are signed and
unsigned incoming messages are refused (pymavlink's parser counts them).
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil

mavutil.set_dialect("ardupilotmega")
mavlink = mavutil.mavlink


def connect(
    device: str, source_system: int, source_component: int, baud: int = 115200, key: bytes | None = None
):
    """A pymavlink connection (``udpin:``, ``udpout:``, ``tcp:`` or a serial device)."""
    conn = mavutil.mavlink_connection(
        device,
        source_system=source_system,
        source_component=source_component,
        baud=baud,
        dialect="ardupilotmega",
    )
    if key is not None:
        # a callback that refuses everything: refused messages are counted (reject_count), not silent
        conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=lambda mav, msg_id: False)
    return conn


def signing_counts(conn) -> dict[str, int]:
    s = conn.mav.signing
    # rejected: unsigned or badly signed messages refused; bad: those with a wrong signature
    return {"good": s.goodsig_count, "bad": s.badsig_count, "rejected": s.reject_count}


def drain(conn, limit: int = 1000):
    """Every message waiting on the connection (non-blocking)."""
    out = []
    for _ in range(limit):
        msg = conn.recv_msg()
        if msg is None:
            break
        if msg.get_type() != "BAD_DATA":
            out.append(msg)
    return out
