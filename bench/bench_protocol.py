"""Encode and decode per datagram, and building and reading a payload by field name (us per call).

The real-time loop runs at 1 kHz and each process encodes or decodes a few datagrams a step, so a
microsecond here is a thousandth of the period. Best of ``--repeat`` runs of ``--number`` calls:
on a shared host the minimum is the figure that the code, not the neighbours, sets.

    python bench/bench_protocol.py [--number 5000] [--repeat 30]
"""

from __future__ import annotations

import argparse
import json
import timeit

import numpy as np

from hil.io.protocol import FIELDS, decode, encode, named, payload


def best_us(call, number: int, repeat: int) -> float:
    return min(timeit.repeat(call, number=number, repeat=repeat)) / number * 1e6


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--number", type=int, default=5000)
    p.add_argument("--repeat", type=int, default=30)
    args = p.parse_args()
    n, r = args.number, args.repeat
    rng = np.random.default_rng(0)
    columns = ("encode", "decode", "payload", "field", "named")
    out: dict[str, dict[str, float]] = {}
    for kind, names in FIELDS.items():
        fields = {name: rng.normal(size=3) for name in names}
        values = payload(kind, **fields)
        data = encode(kind, 1, 2, 3, values=values)
        message = decode(data)
        figures = (
            best_us(lambda: encode(kind, 1, 2, 3, values=values), n, r),  # noqa: B023
            best_us(lambda: decode(data), n, r),  # noqa: B023
            best_us(lambda: payload(kind, **fields), n, r),  # noqa: B023
            best_us(lambda: message.field(names[-1]), n, r),  # noqa: B023
            best_us(lambda: named(kind, values)[names[-1]], n, r),  # noqa: B023
        )
        out[kind.name] = {c: round(f, 3) for c, f in zip(columns, figures, strict=True)}
    print(json.dumps({"unit": "us per call (best of --repeat)", "number": n, "repeat": r, **out}, indent=2))


if __name__ == "__main__":
    main()
