"""Shared-key files for authenticated links (bench HMAC and MAVLink 2 signing).

A key file holds either 64 hex characters (the 32-byte key itself) or a passphrase, whose SHA-256
is the key (the MAVProxy convention). Keys are read from files only, never from the command
line, where other users of the machine could see them.
"""

from __future__ import annotations

import hashlib
from pathlib import Path


def read_key(path: str | Path) -> bytes:
    text = Path(path).read_text().strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    if not text:
        raise ValueError(f"{path}: the key file is empty")
    return hashlib.sha256(text.encode()).digest()
