"""Artificial UDP impairment with Linux netem's vocabulary and semantics (tc-netem(8)).

The kernel here has no netem, and toxiproxy is TCP only (ANCHORS "Artificial latency"), so the
project impairs packets in its own process. :func:`parse` reads a netem-style spec, for example
``delay 20ms 5ms 25% distribution normal loss 1%``, and :class:`Impairment` applies it to each
packet: it returns the packet's release times (none if lost, two if duplicated).
:class:`NetemProxy` forwards UDP on loopback with one impairment per direction. It releases
packets from a heap of due times with a timer that sleeps until shortly before the due time and
then spins, so the timer adds no jitter of its own.

Semantics, after netem:

- ``delay D [J [C%]]``: uniform in ``[D-J, D+J)`` by default. ``distribution normal|pareto|
  paretonormal`` draws ``D + J x`` with ``x`` from the standardised table: normal; Pareto with
  shape 3 (mean 0, sd 1); or paretonormal, ``0.25 normal + 0.75 pareto``. ``C``: correlation;
  each uniform draw is ``(1-C) fresh + C last``, as netem's ``get_crandom``. A jitter wider than
  the packet spacing reorders packets, because the queue is sorted by due time.
- ``loss [random] P [C%]``; ``loss gemodel p [r [1-h [1-k]]]`` (Gilbert-Elliott: ``p`` good to
  bad, ``r`` bad to good, ``1-h`` loss in bad, ``1-k`` loss in good; defaults ``r = 1-p``,
  ``1-h = 100%``, ``1-k = 0``).
- ``duplicate P [C%]``, ``corrupt P [C%]`` (one random bit flipped), ``reorder P [C%] [gap N]``
  (needs a delay: the chosen packets go out at once, the others are delayed), ``rate R``
  (serialisation: ``bits / R`` per packet on a busy link), ``limit N`` (queue length, default 1000).
- ``steps N`` (this project's addition, lockstep only): a delay of exactly N plant steps, applied
  deterministically by the bench, not by a timer.
"""

from __future__ import annotations

import argparse
import heapq
import json
import math
import re
import select
import signal
import socket
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.special import ndtri

DISTRIBUTIONS = ("uniform", "normal", "pareto", "paretonormal")
PARETO_SHAPE = 3.0


class NetemError(ValueError):
    """A spec that does not parse: the message names the token and the reason."""


@dataclass(frozen=True)
class NetemSpec:
    delay_s: float = 0.0
    jitter_s: float = 0.0
    delay_correlation: float = 0.0
    distribution: str = "uniform"
    loss_model: str = "none"  # none | random | gemodel
    loss: float = 0.0
    loss_correlation: float = 0.0
    ge_p: float = 0.0
    ge_r: float = 1.0
    ge_1h: float = 1.0
    ge_1k: float = 0.0
    duplicate: float = 0.0
    duplicate_correlation: float = 0.0
    corrupt: float = 0.0
    corrupt_correlation: float = 0.0
    reorder: float = 0.0
    reorder_correlation: float = 0.0
    reorder_gap: int = 0
    rate_bps: float | None = None
    limit: int = 1000
    steps: int | None = None
    text: str = ""

    @property
    def is_zero(self) -> bool:
        return self == NetemSpec(text=self.text, limit=self.limit)


_TIME = {
    "s": 1.0,
    "sec": 1.0,
    "secs": 1.0,
    "ms": 1e-3,
    "msec": 1e-3,
    "msecs": 1e-3,
    "us": 1e-6,
    "usec": 1e-6,
    "usecs": 1e-6,
    "ns": 1e-9,
}
_RATE = {"bit": 1.0, "kbit": 1e3, "mbit": 1e6, "gbit": 1e9, "bps": 8.0, "kbps": 8e3, "mbps": 8e6, "gbps": 8e9}


def _time(token: str, text: str) -> float:
    m = re.fullmatch(r"([0-9]*\.?[0-9]+)([a-z]*)", token.lower())
    if not m or (m.group(2) or "us") not in _TIME:
        raise NetemError(f"netem spec {text!r}: {token!r} is not a time (e.g. 20ms, 500us, 1s)")
    return float(m.group(1)) * _TIME[m.group(2) or "us"]  # netem's bare number is in us


def _percent(token: str, text: str) -> float:
    m = re.fullmatch(r"([0-9]*\.?[0-9]+)%?", token)
    if not m:
        raise NetemError(f"netem spec {text!r}: {token!r} is not a percentage (e.g. 1%, 0.5%)")
    value = float(m.group(1)) / 100.0
    if not 0.0 <= value <= 1.0:
        raise NetemError(f"netem spec {text!r}: {token!r} is outside 0-100%")
    return value


def _is_percent(token: str | None) -> bool:
    return token is not None and bool(re.fullmatch(r"[0-9]*\.?[0-9]+%", token))


def parse(text: str) -> NetemSpec:
    """A netem-style spec (see the module docstring) as a :class:`NetemSpec`; errors are clear."""
    tokens = text.split()
    values: dict = {"text": text}
    i = 0

    def take() -> str | None:
        nonlocal i
        if i < len(tokens):
            i += 1
            return tokens[i - 1]
        return None

    def peek() -> str | None:
        return tokens[i] if i < len(tokens) else None

    def need(what: str) -> str:
        token = take()
        if token is None:
            raise NetemError(f"netem spec {text!r}: {what} expected after {tokens[i - 1]!r}")
        return token

    while i < len(tokens):
        word = take().lower()
        if word == "delay":
            values["delay_s"] = _time(need("a delay"), text)
            if peek() and re.match(r"[0-9.]", peek()) and not _is_percent(peek()):
                values["jitter_s"] = _time(take(), text)
                if _is_percent(peek()):
                    values["delay_correlation"] = _percent(take(), text)
        elif word == "distribution":
            name = need("a distribution").lower()
            if name not in DISTRIBUTIONS:
                raise NetemError(
                    f"netem spec {text!r}: distribution {name!r} is not one of {', '.join(DISTRIBUTIONS)}"
                )
            values["distribution"] = name
        elif word == "loss":
            kind = peek()
            if kind in ("random", "gemodel"):
                take()
            if kind == "gemodel":
                values["loss_model"] = "gemodel"
                p = _percent(need("p"), text)
                values["ge_p"] = p
                values["ge_r"] = 1.0 - p
                for key in ("ge_r", "ge_1h", "ge_1k"):
                    if _is_percent(peek()):
                        values[key] = _percent(take(), text)
            elif kind == "state":
                raise NetemError(
                    f"netem spec {text!r}: 'loss state' (4-state Markov) is not supported; use gemodel"
                )
            else:
                values["loss_model"] = "random"
                values["loss"] = _percent(need("a loss percentage"), text)
                if _is_percent(peek()):
                    values["loss_correlation"] = _percent(take(), text)
        elif word in ("duplicate", "corrupt"):
            values[word] = _percent(need(f"a {word} percentage"), text)
            if _is_percent(peek()):
                values[f"{word}_correlation"] = _percent(take(), text)
        elif word == "reorder":
            values["reorder"] = _percent(need("a reorder percentage"), text)
            if _is_percent(peek()):
                values["reorder_correlation"] = _percent(take(), text)
            values["reorder_gap"] = 1
            if peek() == "gap":
                take()
                gap = need("a gap")
                if not gap.isdigit() or int(gap) < 1:
                    raise NetemError(f"netem spec {text!r}: gap {gap!r} must be a whole number >= 1")
                values["reorder_gap"] = int(gap)
        elif word == "rate":
            token = need("a rate").lower()
            m = re.fullmatch(r"([0-9]*\.?[0-9]+)([a-z]+)", token)
            if not m or m.group(2) not in _RATE:
                raise NetemError(f"netem spec {text!r}: {token!r} is not a rate (e.g. 1mbit, 100kbit)")
            values["rate_bps"] = float(m.group(1)) * _RATE[m.group(2)]
        elif word == "limit":
            token = need("a packet count")
            if not token.isdigit() or int(token) < 1:
                raise NetemError(f"netem spec {text!r}: limit {token!r} must be a whole number >= 1")
            values["limit"] = int(token)
        elif word == "steps":
            token = need("a number of steps")
            if not token.isdigit():
                raise NetemError(f"netem spec {text!r}: steps {token!r} must be a whole number")
            values["steps"] = int(token)
        else:
            raise NetemError(f"netem spec {text!r}: unknown word {word!r}")
    spec = NetemSpec(**values)
    if spec.reorder > 0 and spec.delay_s == 0:
        raise NetemError(f"netem spec {text!r}: reorder needs a delay (as in netem)")
    if spec.jitter_s > spec.delay_s and spec.distribution == "uniform":
        pass  # allowed: negative draws are clamped at zero, as netem does
    return spec


class _Correlated:
    """netem's correlated uniform: ``(1 - rho) fresh + rho last``."""

    def __init__(self, rng: np.random.Generator, rho: float) -> None:
        self.rng, self.rho, self.last = rng, rho, rng.random()

    def __call__(self) -> float:
        fresh = self.rng.random()
        if self.rho == 0.0:
            return fresh
        self.last = (1.0 - self.rho) * fresh + self.rho * self.last
        return self.last


def _standard(distribution: str, u: float) -> float:
    """The standardised table value at uniform ``u`` (mean 0, sd 1 except paretonormal)."""
    u = min(max(u, 1e-12), 1.0 - 1e-12)
    if distribution == "normal":
        return float(ndtri(u))
    a = PARETO_SHAPE
    mean, sd = a / (a - 1.0), math.sqrt(a / ((a - 1.0) ** 2 * (a - 2.0)))
    pareto = ((1.0 - u) ** (-1.0 / a) - mean) / sd
    if distribution == "pareto":
        return pareto
    return 0.25 * float(ndtri(u)) + 0.75 * pareto  # paretonormal


@dataclass
class ImpairmentStats:
    packets: int = 0
    delivered: int = 0
    lost: int = 0
    duplicated: int = 0
    corrupted: int = 0
    reordered: int = 0
    limit_drops: int = 0
    delays_s: list = field(default_factory=list)  # drawn per released packet

    def as_dict(self) -> dict:
        d = asdict(self)
        delays = np.asarray(d.pop("delays_s"))
        if delays.size:
            d["delay_ms"] = {
                "mean": float(delays.mean() * 1e3),
                "sd": float(delays.std() * 1e3),
                "p50": float(np.percentile(delays, 50) * 1e3),
                "p99": float(np.percentile(delays, 99) * 1e3),
            }
        return d


class Impairment:
    """One direction of a link: ``schedule(data, now_s)`` gives ``[(due_s, data), ...]``."""

    def __init__(self, spec: NetemSpec, seed: int = 1) -> None:
        self.spec = spec
        self.rng = np.random.default_rng(seed)
        s = spec
        self.u_delay = _Correlated(self.rng, s.delay_correlation)
        self.u_loss = _Correlated(self.rng, s.loss_correlation)
        self.u_dup = _Correlated(self.rng, s.duplicate_correlation)
        self.u_corrupt = _Correlated(self.rng, s.corrupt_correlation)
        self.u_reorder = _Correlated(self.rng, s.reorder_correlation)
        self.bad_state = False
        self.reorder_counter = 0
        self.link_free_s = 0.0
        self.queued = 0  # packets waiting (the proxy keeps this up to date)
        self.stats = ImpairmentStats()

    def draw_delay(self) -> float:
        s = self.spec
        if s.jitter_s == 0.0:
            return s.delay_s
        u = self.u_delay()
        if s.distribution == "uniform":
            value = s.delay_s + s.jitter_s * (2.0 * u - 1.0)
        else:
            value = s.delay_s + s.jitter_s * _standard(s.distribution, u)
        return max(0.0, value)

    def lost(self) -> bool:
        s = self.spec
        if s.loss_model == "random":
            return self.u_loss() < s.loss
        if s.loss_model == "gemodel":
            if self.bad_state:
                if self.rng.random() < s.ge_r:
                    self.bad_state = False
            elif self.rng.random() < s.ge_p:
                self.bad_state = True
            return self.rng.random() < (s.ge_1h if self.bad_state else s.ge_1k)
        return False

    def corrupted(self, data: bytes) -> bytes:
        flipped = bytearray(data)
        if flipped:
            bit = int(self.rng.integers(len(flipped) * 8))
            flipped[bit // 8] ^= 1 << (bit % 8)
        return bytes(flipped)

    def schedule(self, data: bytes, now_s: float) -> list[tuple[float, bytes]]:
        s = self.spec
        self.stats.packets += 1
        if self.queued >= s.limit:
            self.stats.limit_drops += 1
            return []
        if self.lost():
            self.stats.lost += 1
            return []
        copies = 1
        if s.duplicate > 0 and self.u_dup() < s.duplicate:
            copies = 2
            self.stats.duplicated += 1
        out = []
        for _ in range(copies):
            packet = data
            if s.corrupt > 0 and self.u_corrupt() < s.corrupt:
                packet = self.corrupted(data)
                self.stats.corrupted += 1
            delay = self.draw_delay()
            if s.reorder > 0:  # netem: gap == 0 or inside the gap, or not chosen: delayed
                if self.reorder_counter < s.reorder_gap - 1 or self.u_reorder() >= s.reorder:
                    self.reorder_counter += 1
                else:
                    delay = 0.0
                    self.reorder_counter = 0
                    self.stats.reordered += 1
            due = now_s + delay
            if s.rate_bps:
                start = max(due, self.link_free_s)
                due = start + len(packet) * 8.0 / s.rate_bps
                self.link_free_s = due
            if len(self.stats.delays_s) < 100_000:  # the first 100,000 draws: bounded memory
                self.stats.delays_s.append(due - now_s)
            out.append((due, packet))
        self.stats.delivered += len(out)
        return out


class NetemProxy:
    """UDP proxy on loopback: clients -> ``listen`` -> impaired -> ``forward``, and replies back.

    Forward packets go out of a second socket, so the target's replies come back to it; they are
    impaired with the reverse spec and sent to the last client address. Release: a heap of due
    times; ``select`` until ``spin_s`` before the next, then spin.
    """

    def __init__(
        self,
        listen,
        forward,
        spec: NetemSpec,
        reverse: NetemSpec | None = None,
        seed: int = 1,
        spin_s: float = 500e-6,
    ) -> None:
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.front.bind(listen)
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.back.bind((listen[0], 0))
        self.forward = forward
        self.client = None
        self.impair = {
            "forward": Impairment(spec, seed),
            "reverse": Impairment(reverse or NetemSpec(), seed + 1),
        }
        self.heap: list = []
        self.counter = 0
        self.spin_s = spin_s
        self.schedule_errors_us: list[float] = []
        self.stop = False

    @property
    def address(self):
        return self.front.getsockname()

    def _receive(self, sock, direction: str) -> None:
        while True:
            try:
                data, source = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            now = time.monotonic()
            if direction == "forward":
                self.client = source
                target, out = self.forward, self.back
            else:
                if self.client is None:
                    continue
                target, out = self.client, self.front
            impairment = self.impair[direction]
            for due, packet in impairment.schedule(data, now):
                self.counter += 1
                heapq.heappush(self.heap, (due, self.counter, packet, target, out, direction))
                impairment.queued += 1

    def _release_due(self) -> None:
        while self.heap and self.heap[0][0] <= time.monotonic():
            due, _, packet, target, out, direction = heapq.heappop(self.heap)
            self.impair[direction].queued -= 1
            try:
                out.sendto(packet, target)
            except OSError:
                pass
            if len(self.schedule_errors_us) < 100_000:
                self.schedule_errors_us.append((time.monotonic() - due) * 1e6)

    def run(self, duration_s: float | None = None) -> None:
        self.front.setblocking(False)
        self.back.setblocking(False)
        end = time.monotonic() + duration_s if duration_s else math.inf
        socks = [self.front, self.back]
        while not self.stop and time.monotonic() < end:
            next_due = self.heap[0][0] if self.heap else time.monotonic() + 0.05
            wait = next_due - time.monotonic() - self.spin_s
            readable, _, _ = select.select(socks, [], [], max(0.0, min(wait, 0.05)))
            for sock in readable:
                self._receive(sock, "forward" if sock is self.front else "reverse")
            if self.heap and self.heap[0][0] - time.monotonic() <= self.spin_s:
                while self.heap and time.monotonic() < self.heap[0][0]:
                    for sock in socks:
                        self._receive(sock, "forward" if sock is self.front else "reverse")
                self._release_due()

    def report(self) -> dict:
        errors = np.asarray(self.schedule_errors_us)
        return {
            "forward": {"spec": self.impair["forward"].spec.text, **self.impair["forward"].stats.as_dict()},
            "reverse": {"spec": self.impair["reverse"].spec.text, **self.impair["reverse"].stats.as_dict()},
            "schedule_error_us": {
                "p50": float(np.percentile(errors, 50)) if errors.size else None,
                "p99": float(np.percentile(errors, 99)) if errors.size else None,
                "max": float(errors.max()) if errors.size else None,
            },
        }

    def close(self) -> None:
        self.front.close()
        self.back.close()


def main(argv: list[str] | None = None) -> int:
    from hil.realtime import parse_address  # noqa: PLC0415

    parser = argparse.ArgumentParser(prog="hil netem", description=__doc__.splitlines()[0])
    parser.add_argument("--listen", required=True, help="HOST:PORT the senders send to")
    parser.add_argument("--forward", required=True, help="HOST:PORT the packets go on to")
    parser.add_argument("--reverse", default="", help="spec for the replies (default: none)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--duration", type=float, help="stop after this long (s)")
    parser.add_argument("--report", help="write the statistics JSON here at the end")
    parser.add_argument(
        "spec", nargs="*", help="netem spec, e.g. delay 20ms 5ms 25%% distribution normal loss 1%%"
    )
    args = parser.parse_args(argv)
    try:
        spec, reverse = parse(" ".join(args.spec)), parse(args.reverse)
        listen, forward = parse_address(args.listen), parse_address(args.forward)
    except ValueError as exc:
        print(f"hil netem: {exc}", file=sys.stderr)
        return 2
    if spec.steps is not None:
        print(
            "hil netem: 'steps N' is a lockstep delay applied by `hil run`, not by the proxy", file=sys.stderr
        )
        return 2
    proxy = NetemProxy(listen, forward, spec, reverse, seed=args.seed)

    def on_signal(signum, frame):
        proxy.stop = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    print(f"READY netem {proxy.address[0]}:{proxy.address[1]}", flush=True)
    try:
        proxy.run(args.duration)
    finally:
        if args.report:
            Path(args.report).write_text(json.dumps(proxy.report(), indent=2))
        proxy.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
