"""The doc tables are the code's: docs/protocol.md and docs/recording.md hold what hil.io.protocol_doc
renders, and the byte offsets they give are where an encoded datagram has its values."""

from __future__ import annotations

import re
import shutil
import struct

import numpy as np
import pytest

from hil.io import protocol_doc
from hil.io.protocol import FIELDS, FLAG_CRC, ControlCode, MessageType, encode, payload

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
    expected = {"magic": b"PFHL", "version": 1, "type": 2, "flags": FLAG_CRC, "seq": 70000, "step": 12345,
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
    doc.write_text(doc.read_text().replace("| 4 | uint8 | version | 1 |", "| 4 | uint8 | version | 2 |"))
    assert protocol_doc.main([]) == 1
    assert "+| 4 | uint8 | version | 1 |" in capsys.readouterr().out
    assert protocol_doc.main(["--write"]) == 0 and protocol_doc.main([]) == 0
    assert doc.read_text() == DOC.read_text()
