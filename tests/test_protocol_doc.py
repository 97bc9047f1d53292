"""The doc tables are the code's: docs/protocol.md and docs/recording.md hold what hil.io.protocol_doc
renders, and the byte offsets they give are where an encoded datagram has its values."""

from __future__ import annotations

import hashlib
import hmac
import re
import shutil
import struct
import zlib

import numpy as np
import pytest

from hil.io import protocol_doc
from hil.io.protocol import (
    CHECKS,
    FIELDS,
    FLAG_CRC,
    REJECT_REASONS,
    SIZES,
    ControlCode,
    MessageType,
    ProtocolError,
    decode,
    encode,
    payload,
)

DOC = protocol_doc.ROOT / "docs" / "protocol.md"
STRUCT = {"4 bytes": "4s", "uint8": "B", "uint16": "H", "uint32": "I", "int64": "q", "float64": "d"}


@pytest.mark.parametrize("name", list(protocol_doc.DOCS))
def test_the_docs_hold_the_generated_tables(name):
    text = (protocol_doc.ROOT / name).read_text()
    assert protocol_doc.blocks(text) == list(protocol_doc.DOCS[name])
    assert protocol_doc.refresh(text) == text, f"{name} is out of date: python -m hil.io.protocol_doc --write"


def _rows(section: str) -> list[list[str]]:
    """The body rows of the markdown table under ``section`` (a line of docs/protocol.md)."""
    lines = DOC.read_text().split(section, 1)[1].splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("|")) + 2
    rows = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip("|").split("|")])
    return rows


def test_the_documented_header_offsets_are_where_the_header_is():
    data = encode(MessageType.COMMAND, 70000, 12345, -5, values=np.zeros((5, 3)), send_time_ns=987654321)
    expected = {"magic": b"PFHL", "version": 2, "type": 2, "flags": FLAG_CRC, "seq": 70000, "step": 12345,
                "sim_time_ns": -5, "send_time_ns": 987654321}  # fmt: skip
    rows = _rows("## Header")
    assert [row[2] for row in rows] == list(expected)
    for offset, kind, name, _ in rows:
        assert struct.unpack_from("<" + STRUCT[kind], data, int(offset))[0] == expected[name], name


@pytest.mark.parametrize("kind", list(FIELDS))
def test_the_documented_field_offsets_are_where_the_fields_are(kind):
    by_name = {name: np.arange(3.0) + 10 * row for row, name in enumerate(FIELDS[kind])}
    data = encode(kind, 1, 2, 3, values=payload(kind, **by_name))
    rows = _rows(f"### {kind.name} ({int(kind)})")
    assert [row[1].strip("`") for row in rows] == list(FIELDS[kind])
    for offset, name, _unit, _meaning in rows:
        assert struct.unpack_from("<3d", data, int(offset)) == tuple(by_name[name.strip("`")]), name
    summary = next(row for row in _rows("## Payloads") if row[0] == f"{kind.name} ({int(kind)})")
    header, body = (int(n) for n in summary[3].split("+"))
    assert len(data) == header + body + 4  # and the CRC-32


def test_the_documented_control_payload_is_where_it_is():
    data = encode(MessageType.CONTROL, 1, 2, 3, code=ControlCode.RESET, argument=2.5)
    values = {"code": int(ControlCode.RESET), "reserved": 0, "argument": 2.5}
    rows = _rows("### CONTROL (4)")
    assert [row[2] for row in rows] == list(values)
    for offset, kind, name, _ in rows:
        assert struct.unpack_from("<" + STRUCT[kind], data, int(offset))[0] == values[name]
    codes = dict(re.findall(r"(\d+) (\w+)", rows[0][3]))
    assert codes == {str(int(c)): c.name for c in ControlCode}


def test_refresh_rewrites_a_stale_block_and_keeps_the_prose():
    stale = "prose before\n<!-- generated: discards -->\n- `stale`: wrong\n<!-- end -->\nprose after\n"
    fresh = protocol_doc.refresh(stale)
    assert fresh.startswith("prose before\n<!-- generated: discards -->\n") and fresh.endswith(
        "<!-- end -->\nprose after\n"
    )
    assert "wrong" not in fresh and protocol_doc.discards() in fresh
    assert protocol_doc.refresh(fresh) == fresh
    with pytest.raises(ValueError, match="unknown generated block"):
        protocol_doc.refresh("<!-- generated: nonsense -->\n<!-- end -->\n")


def test_the_command_reports_a_stale_doc_and_writes_it(tmp_path, monkeypatch, capsys):
    for name in protocol_doc.DOCS:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(protocol_doc.ROOT / name, tmp_path / name)
    monkeypatch.setattr(protocol_doc, "ROOT", tmp_path)
    assert protocol_doc.main([]) == 0
    doc = tmp_path / "docs" / "protocol.md"
    doc.write_text(doc.read_text().replace("| 4 | uint8 | version | 2 |", "| 4 | uint8 | version | 1 |"))
    assert protocol_doc.main([]) == 1
    assert "+| 4 | uint8 | version | 2 |" in capsys.readouterr().out
    assert protocol_doc.main(["--write"]) == 0 and protocol_doc.main([]) == 0
    assert doc.read_text() == DOC.read_text()


KEY = bytes(range(32))


def _datagram(kind: MessageType, flags: int) -> bytes:
    """A datagram of ``kind`` with ``flags``, built from the doc's words alone (CRC, then tag)."""
    if kind == MessageType.CONTROL:
        body = encode(kind, 1, 2, 3, code=ControlCode.STOP, flags=0, send_time_ns=0)
    else:
        body = encode(kind, 1, 2, 3, values=np.ones((len(FIELDS[kind]), 3)), flags=0, send_time_ns=0)
    body = body[:6] + struct.pack("<H", flags) + body[8:]
    if flags & 1:
        body += struct.pack("<I", zlib.crc32(body))
    if flags & 2:
        body += hmac.new(KEY, body, hashlib.sha256).digest()[:16]
    return body


@pytest.mark.parametrize("kind", list(MessageType))
def test_the_documented_trailers_are_where_the_code_puts_them_and_accepts_them(kind):
    """Each cell of the byte-by-byte table: the bytes the doc describes are what the senders send
    (flags 1 without a key, 2 with one) and what a receiver accepts (all four forms; with a key,
    only the tagged ones)."""
    rows = {row[0]: row for row in _rows("## The datagram, byte by byte")}
    row = rows[f"{kind.name} ({int(kind)})"]
    for flags, cell in enumerate(row[3:7]):
        data = _datagram(kind, flags)
        assert cell.endswith(f"{len(data)} bytes"), (flags, cell)
        spans = {name: (int(a), int(b)) for name, a, b in re.findall(r"(CRC|tag) (\d+)-(\d+)", cell)}
        if "CRC" in spans:
            a, b = spans["CRC"]
            assert data[a : b + 1] == struct.pack("<I", zlib.crc32(data[:a]))
        if "tag" in spans:
            a, b = spans["tag"]
            assert b + 1 == len(data) and data[a:] == hmac.new(KEY, data[:a], hashlib.sha256).digest()[:16]
        assert decode(data, key=None).kind == kind
        if flags & 2:
            assert decode(data, key=KEY).kind == kind
        else:
            with pytest.raises(ProtocolError, match="unauthenticated"):
                decode(data, key=KEY)
    plain = encode(kind, 1, 2, 3, **_payload(kind))
    keyed = encode(kind, 1, 2, 3, key=KEY, **_payload(kind))
    assert struct.unpack_from("<H", plain, 6)[0] == 1 and plain == _datagram(kind, 1)
    assert struct.unpack_from("<H", keyed, 6)[0] == 2 and keyed == _datagram(kind, 2)


def _payload(kind: MessageType) -> dict:
    if kind == MessageType.CONTROL:
        return {"code": ControlCode.STOP, "send_time_ns": 0}
    return {"values": np.ones((len(FIELDS[kind]), 3)), "send_time_ns": 0}


def _reason(data: bytes, key: bytes | None = KEY, expect=None) -> str:
    with pytest.raises(ProtocolError) as info:
        decode(data, expect=expect, key=key)
    return info.value.reason


def test_the_checks_run_in_the_documented_order():
    """Datagrams that fail two checks are rejected for the one the doc lists first."""
    listed = re.findall(r"^\d+\. `(\w+)`", DOC.read_text(), re.M)
    assert listed == [reason for reason, _ in CHECKS]
    assert set(listed) == set(REJECT_REASONS)
    good = _datagram(MessageType.STATE, 3)  # CRC and tag

    def corrupt(data: bytes, at: int, value: int) -> bytes:
        return data[:at] + bytes([value]) + data[at + 1 :]

    crc, tag_end = SIZES[MessageType.STATE], SIZES[MessageType.STATE] + 4 + 16 - 1  # first and last byte
    bad_crc = corrupt(good, crc, good[crc] ^ 1)  # a wrong CRC under a tag that matches it
    bad_crc = bad_crc[: crc + 4] + hmac.new(KEY, bad_crc[: crc + 4], hashlib.sha256).digest()[:16]
    cases = [  # (reported, also failed, datagram)
        ("magic", "version", corrupt(corrupt(good, 0, 0), 4, 9)),
        ("version", "type", corrupt(corrupt(good, 4, 9), 5, 77)),
        ("type", "size", corrupt(good, 5, 77)[:-1]),  # the exact size needs a known type
        ("unauthenticated", "checksum", corrupt(_datagram(MessageType.STATE, 1), crc, 0)),
        ("checksum", "auth", corrupt(bad_crc, tag_end, bad_crc[tag_end] ^ 1)),
        ("checksum", "nonfinite", _nonfinite(corrupt_crc=True)),
        ("auth", "nonfinite", _nonfinite(corrupt_crc=False, wrong_key=True)),
    ]
    for reported, also, data in cases:
        assert listed.index(reported) < len(listed) - 1 - listed[::-1].index(also), (reported, also)
        assert _reason(data) == reported, (reported, also)
    assert _reason(bad_crc) == "checksum"  # the tag is right: the CRC is what is wrong
    assert _reason(corrupt(good, tag_end, good[tag_end] ^ 1)) == "auth"  # the CRC is right, the tag is not
    assert _reason(_datagram(MessageType.STATE, 1)[:-1], key=None) == "size"


def _nonfinite(corrupt_crc: bool, wrong_key: bool = False) -> bytes:
    data = bytearray(_datagram(MessageType.STATE, 0))
    data[6:8] = struct.pack("<H", 3)
    data[32:40] = struct.pack("<d", float("nan"))
    data += struct.pack("<I", zlib.crc32(bytes(data)) ^ (1 if corrupt_crc else 0))
    data += hmac.new(b"x" * 32 if wrong_key else KEY, bytes(data), hashlib.sha256).digest()[:16]
    return bytes(data)


def test_the_documented_default_ports_are_the_processes():
    from hil.realtime.options import HOST, PORTS

    rows = _rows("## Default ports")
    assert {row[0].split(" ")[0]: row[1] for row in rows} == {n: f"{HOST}:{p}" for n, p in PORTS.items()}
