#!/usr/bin/env python3
"""A third-party controller for the parafoil-hil bench, written from docs/protocol.md alone.

It needs nothing but the Python standard library: no numpy, no ``hil`` package. It takes the
controller's place in the loop: it receives each STATE datagram from the plant, computes a
proportional-derivative torque on the attitude error (a plain PD law, not the paper's FPBSMC),
and sends a COMMAND datagram for the same step to the servo bridge.

    python examples/reference_peer.py --bind 127.0.0.1:47002 --bridge 127.0.0.1:47003 \
        --kp 2e5 --kd 1e5 [--key-file KEY]

What it does, as the doc says (section by section):

- Header: 32 bytes, ``<4sBBHIIqq``: magic ``PFHL``, version 2, type, flags, seq, step,
  sim_time_ns, send_time_ns.
- The datagram byte by byte: with flag bit 0, a uint32 CRC-32 (zlib) of header and payload
  follows the payload; with flag bit 1, the first 16 bytes of HMAC-SHA256 of every byte before
  it end the datagram. Without a key this peer sends flags 1 (CRC); with a key, flags 2 (tag).
- The key file: 64 hex characters are the key; any other text is a passphrase whose SHA-256 is
  the key; surrounding white space is not part of it.
- STATE (1) payload: 8 fields of 3 float64 values (attitude, attitude_rate, body_rate,
  substage_attitude, position, velocity, disturbance, applied_torque); COMMAND (2): 5 fields (torque,
  disturbance_estimate, reference, reference_rate, bound); ``bound`` -1 when the law has none.
- Checks, in order: size, magic, version, type, exact size, tag, CRC, finite values; a CONTROL
  (4) STOP (code 6) ends the run. ``seq`` counts every datagram sent, from 0, never reset.

``--report PATH`` writes what it saw and sent (JSON), for a test or an integrator to compare with
what the bridge received.
"""

from __future__ import annotations

import argparse
import hashlib
import hmac
import json
import math
import socket
import struct
import sys
import time
import zlib

HEADER = struct.Struct("<4sBBHIIqq")
MAGIC, VERSION = b"PFHL", 2
STATE, COMMAND, CONTROL = 1, 2, 4
STOP = 6
FLAG_CRC, FLAG_AUTH = 0x1, 0x2
TAG_SIZE = 16
STATE_FLOATS, COMMAND_FLOATS = 8 * 3, 5 * 3
PAYLOAD_SIZE = {STATE: 8 * STATE_FLOATS, COMMAND: 8 * COMMAND_FLOATS, CONTROL: 16}


def read_key(path: str) -> bytes:
    text = open(path).read().strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    return hashlib.sha256(text.encode()).digest()


def address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return host, int(port)


class Rejected(Exception):
    pass


def parse(data: bytes, key: bytes | None) -> tuple[int, int, int, int, bytes]:
    """(type, seq, step, sim_time_ns, payload) of a datagram that passes the documented checks."""
    if len(data) < HEADER.size:
        raise Rejected("size")
    magic, version, kind, flags, seq, step, sim_ns, _send_ns = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise Rejected("magic")
    if version != VERSION:
        raise Rejected("version")
    if kind not in (STATE, CONTROL):
        raise Rejected("type")
    end = HEADER.size + PAYLOAD_SIZE[kind]
    crc_end = end + (4 if flags & FLAG_CRC else 0)
    if len(data) != crc_end + (TAG_SIZE if flags & FLAG_AUTH else 0):
        raise Rejected("size")
    if key is not None and not flags & FLAG_AUTH:
        raise Rejected("unauthenticated")
    if flags & FLAG_CRC and struct.unpack_from("<I", data, end)[0] != zlib.crc32(data[:end]):
        raise Rejected("checksum")
    if key is not None:
        tag = hmac.new(key, data[:crc_end], hashlib.sha256).digest()[:TAG_SIZE]
        if not hmac.compare_digest(tag, data[crc_end:]):
            raise Rejected("auth")
    return kind, seq, step, sim_ns, data[HEADER.size : end]


def build(seq: int, step: int, sim_ns: int, values: list[float], key: bytes | None) -> bytes:
    """A COMMAND datagram: flags 1 and a CRC without a key, flags 2 and a tag with one."""
    flags = FLAG_AUTH if key is not None else FLAG_CRC
    body = HEADER.pack(MAGIC, VERSION, COMMAND, flags, seq, step, sim_ns, time.time_ns())
    body += struct.pack(f"<{COMMAND_FLOATS}d", *values)
    if flags & FLAG_CRC:
        body += struct.pack("<I", zlib.crc32(body))
    if flags & FLAG_AUTH:
        body += hmac.new(key, body, hashlib.sha256).digest()[:TAG_SIZE]  # type: ignore[arg-type]
    return body


def control(state: tuple[float, ...], kp: float, kd: float, reference: tuple[float, float, float]):
    """The PD torque per axis and the COMMAND payload (torque, estimate 0, reference, rate 0, no bound)."""
    attitude, rate = state[0:3], state[3:6]
    torque = [-kp * (attitude[i] - reference[i]) - kd * rate[i] for i in range(3)]
    return torque, [*torque, 0.0, 0.0, 0.0, *reference, 0.0, 0.0, 0.0, -1.0, -1.0, -1.0]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bind", default="127.0.0.1:47002", help="where STATE arrives (default %(default)s)")
    p.add_argument("--bridge", default="127.0.0.1:47003", help="where COMMAND goes (default %(default)s)")
    p.add_argument("--key-file", help="the bench's shared key file (authenticated links)")
    p.add_argument("--kp", type=float, default=0.0, help="proportional gain, N m/rad (default 0)")
    p.add_argument("--kd", type=float, default=0.0, help="derivative gain, N m s/rad (default 0)")
    p.add_argument("--reference", type=float, nargs=3, default=[0.0, 0.0, 0.0], help="rad (default 0 0 0)")
    p.add_argument("--exit-after-s", type=float, default=10.0, help="stop after this long silent (s)")
    p.add_argument("--report", help="write a JSON report of what was received and sent here")
    args = p.parse_args(argv)
    key = read_key(args.key_file) if args.key_file else None
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(address(args.bind))
    sock.settimeout(args.exit_after_s)
    bridge = address(args.bridge)
    reference = tuple(args.reference)
    print(f"READY reference_peer {sock.getsockname()[0]}:{sock.getsockname()[1]}", flush=True)
    seq = 0
    report: dict = {"states": 0, "commands": 0, "rejected": {}, "stopped": False, "steps": [], "torques": []}
    try:
        while True:
            try:
                data, _ = sock.recvfrom(2048)
            except TimeoutError:
                break
            try:
                kind, _seq, step, sim_ns, payload = parse(data, key)
            except Rejected as exc:
                report["rejected"][str(exc)] = report["rejected"].get(str(exc), 0) + 1
                continue
            if kind == CONTROL:
                if struct.unpack_from("<I", payload)[0] == STOP:
                    report["stopped"] = True
                    break
                continue
            state = struct.unpack(f"<{STATE_FLOATS}d", payload)
            if not all(math.isfinite(v) for v in state):
                report["rejected"]["nonfinite"] = report["rejected"].get("nonfinite", 0) + 1
                continue
            report["states"] += 1
            torque, values = control(state, args.kp, args.kd, reference)  # type: ignore[arg-type]
            sock.sendto(build(seq, step, sim_ns, values, key), bridge)
            seq = (seq + 1) & 0xFFFFFFFF
            report["commands"] += 1
            report["steps"].append(step)
            report["torques"].append(torque)
    finally:
        sock.close()
        if args.report:
            with open(args.report, "w") as f:
                json.dump(report, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
