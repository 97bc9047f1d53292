"""The tables of docs/protocol.md and docs/recording.md, rendered from the definitions they document.

A doc holds each table between ``<!-- generated: NAME -->`` and ``<!-- end -->``; :func:`refresh`
renders every such block again from :mod:`hil.io.protocol` (header, layouts, counters) and
:mod:`hil.io.telemetry` (the MCAP's topics), and leaves the prose around them alone.
``tests/test_protocol_doc.py`` fails when a doc differs from what this renders;
``python -m hil.io.protocol_doc --write`` brings the docs up to date.
"""

from __future__ import annotations

import argparse
import difflib
import re
import struct
import sys
from collections.abc import Callable
from pathlib import Path

from hil.io.protocol import (
    CHECKS,
    CONTROL_FIELDS,
    CONTROL_ROUTES,
    CRC,
    DISCARDS,
    FIELDS,
    HEADER,
    HEADER_FIELDS,
    HEADER_SIZE,
    LAYOUTS,
    LINK_COUNTERS,
    LINK_TRANSIT,
    RECEIVER_COUNTERS,
    SIZES,
    TAG_SIZE,
    MessageType,
    Slot,
    payload_size,
)

ROOT = Path(__file__).resolve().parents[2]
BLOCK = re.compile(r"(<!-- generated: (?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- end -->)", re.S)
TYPES = {"4s": "4 bytes", "B": "uint8", "H": "uint16", "I": "uint32", "q": "int64", "d": "float64"}


def _table(head: tuple[str, ...], rows) -> list[str]:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return lines


def _slots(slots: tuple[Slot, ...], start: int) -> list[str]:
    """Offset, type, name and meaning of fixed-size slots packed one after another from ``start``."""
    rows, offset = [], start
    for slot in slots:
        rows.append((offset, TYPES[slot.code], slot.name, slot.meaning))
        offset += struct.calcsize("<" + slot.code)
    return _table(("offset", "type", "field", "meaning"), rows)


def _route(pairs) -> str:
    return ", ".join(f"{a} → {b}" for a, b in pairs)


def _title(kind: MessageType) -> str:
    return f"{kind.name} ({int(kind)})"


def header() -> str:
    lines = [f"{HEADER_SIZE} bytes, little endian, `struct` format `{HEADER.format}`:", ""]
    return "\n".join(lines + _slots(HEADER_FIELDS, 0))


def payloads() -> str:
    """The summary of every type, then one table per layout with each field's offset in the datagram."""
    routes = {kind: _route([(layout.sender, layout.receiver)]) for kind, layout in LAYOUTS.items()}
    rows = [
        (_title(kind), routes[kind], ", ".join(FIELDS[kind]), f"{HEADER_SIZE} + {payload_size(kind)}")
        for kind in LAYOUTS
    ]
    control = MessageType.CONTROL
    names = ", ".join(slot.name for slot in CONTROL_FIELDS)
    rows.append((_title(control), _route(CONTROL_ROUTES), names, f"{HEADER_SIZE} + {payload_size(control)}"))
    lines = _table(("type", "direction", "fields, in order", "bytes"), rows)
    for kind, layout in LAYOUTS.items():
        lines += ["", f"### {_title(kind)}: {routes[kind]}", ""]
        lines += _table(
            ("offset", "field", "unit", "meaning"),
            (
                (HEADER_SIZE + 24 * row, f"`{f.name}`", f.unit or "-", f.meaning)
                for row, f in enumerate(layout.fields)
            ),
        )
    lines += ["", f"### {_title(control)}: {_route(CONTROL_ROUTES)}", ""]
    return "\n".join(lines + _slots(CONTROL_FIELDS, HEADER_SIZE))


def _span(start: int, size: int) -> str:
    return f"{start}-{start + size - 1}"


def datagrams() -> str:
    """Every type's datagram byte by byte, for each setting of the two trailer flags."""
    rows = []
    for kind in (*LAYOUTS, MessageType.CONTROL):
        end = SIZES[kind]
        rows.append(
            (
                _title(kind),
                _span(0, HEADER_SIZE),
                _span(HEADER_SIZE, payload_size(kind)),
                f"{end} bytes",
                f"CRC {_span(end, CRC.size)}; {end + CRC.size} bytes",
                f"tag {_span(end, TAG_SIZE)}; {end + TAG_SIZE} bytes",
                f"CRC {_span(end, CRC.size)}, tag {_span(end + CRC.size, TAG_SIZE)}; "
                f"{end + CRC.size + TAG_SIZE} bytes",
            )
        )
    head = (
        "type",
        "header",
        "payload",
        "flags 0: nothing after the payload",
        "flags 1: CRC (sent here without a key)",
        "flags 2: tag (sent here with a key)",
        "flags 3: CRC and tag (accepted)",
    )
    return "\n".join(_table(head, rows))


def checks() -> str:
    lines = [
        "Before decoding, each receiving socket drops what a single source sends beyond its rate limit "
        "(counted apart, as `rate_limited`). Then, in this order:",
        "",
    ]
    lines += [f"{i}. `{reason}`: {meaning};" for i, (reason, meaning) in enumerate(CHECKS, start=1)]
    lines[-1] = lines[-1][:-1] + "."
    return "\n".join(lines)


def discards() -> str:
    lines = ["Valid datagrams that are not used are counted as `discarded` by reason:"]
    lines += [f"- `{reason}`: {meaning};" for reason, meaning in DISCARDS.items()]
    lines[-1] = lines[-1][:-1] + "."
    return "\n".join(lines)


def counters() -> str:
    lines = ["What the receiving end of a link counts (`LinkStats`; each link in a process's report):", ""]
    lines += _table(("counter", "meaning"), ((f"`{n}`", m) for n, m in RECEIVER_COUNTERS.items()))
    transit = ", ".join(f"`transit_{p}_us`" for p in LINK_TRANSIT)
    lines += [
        "",
        f"A link in the run summary (`links`) and in the MCAP's `/links` messages (with {transit}):",
        "",
    ]
    lines += _table(("counter", "meaning"), ((f"`{n}`", m) for n, m in LINK_COUNTERS.items()))
    return "\n".join(lines)


def batch() -> str:
    """The recorder's batch (:mod:`hil.io.copies`): its header, the datagrams after it, its rejects."""
    from hil.io.copies import BATCH_AGE_NS, BATCH_BYTES, BATCH_FIELDS, BATCH_HEADER, BATCH_REJECTS, LENGTH

    lines = [f"{BATCH_HEADER.size} bytes, little endian, `struct` format `{BATCH_HEADER.format}`:", ""]
    lines += _slots(BATCH_FIELDS, 0)
    lines += [
        "",
        f"Then `count` times: a {TYPES[LENGTH.format[-1]]} length `n`, then `n` bytes, one datagram exactly "
        f"as it would be sent alone (header, payload, CRC or tag). A batch is at most {BATCH_BYTES} bytes; "
        f"a sender sends it when the next copy would not fit, when its oldest copy is "
        f"{BATCH_AGE_NS / 1e6:g} ms old, and when it closes.",
        "",
        "A batch whose framing does not hold is dropped whole, none of its datagrams looked at, and "
        "counted in the recorder's report (`batches.rejected`) by reason:",
    ]
    lines += [f"- `{reason}`: {meaning};" for reason, meaning in BATCH_REJECTS.items()]
    lines[-1] = lines[-1][:-1] + "."
    return "\n".join(lines)


def topics() -> str:
    from hil.io.telemetry import LOG_TOPICS

    rows = ((f"`{topic}`", f"`{schema}`", content, when) for topic, schema, content, when in LOG_TOPICS)
    return "\n".join(_table(("topic", "schema", "fields", "when"), rows))


SECTIONS: dict[str, Callable[[], str]] = {
    "header": header,
    "payloads": payloads,
    "datagrams": datagrams,
    "checks": checks,
    "discards": discards,
    "counters": counters,
    "batch": batch,
    "topics": topics,
}
DOCS = {
    "docs/protocol.md": ("header", "payloads", "datagrams", "checks", "discards", "counters", "batch"),
    "docs/recording.md": ("topics",),
}


def blocks(text: str) -> list[str]:
    """The names of the generated blocks of a doc, in order."""
    return [m["name"] for m in BLOCK.finditer(text)]


def refresh(text: str) -> str:
    """``text`` with the body of every generated block rendered again."""

    def render(match: re.Match) -> str:
        if match["name"] not in SECTIONS:
            raise ValueError(f"unknown generated block {match['name']!r} (known: {', '.join(SECTIONS)})")
        return f"{match[1]}{SECTIONS[match['name']]()}\n{match[4]}"

    return BLOCK.sub(render, text)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hil.io.protocol_doc", description=__doc__.splitlines()[0])
    p.add_argument("--write", action="store_true", help="rewrite the docs' generated blocks in place")
    args = p.parse_args(argv)
    stale = 0
    for name, expected in DOCS.items():
        path = ROOT / name
        text = path.read_text()
        if blocks(text) != list(expected):
            print(f"{name}: generated blocks {blocks(text)}, expected {list(expected)}", file=sys.stderr)
            return 2
        fresh = refresh(text)
        if fresh == text:
            continue
        if args.write:
            path.write_text(fresh)
            print(f"{name}: refreshed")
        else:
            stale += 1
            sys.stdout.writelines(
                difflib.unified_diff(text.splitlines(True), fresh.splitlines(True), name, name)
            )
    if stale:
        print(f"{stale} doc(s) out of date: python -m hil.io.protocol_doc --write", file=sys.stderr)
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())
