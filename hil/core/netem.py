"""Artificial UDP impairment with Linux netem's vocabulary and semantics (tc-netem(8)).

The kernel here has no netem, and toxiproxy is TCP only (ANCHORS "Artificial latency"), so the
project impairs packets in its own process. :func:`parse` reads a netem-style spec, for example
``delay 20ms 5ms 25% distribution normal loss 1%``, and :class:`Impairment` applies it to each
packet: it returns the packet's release times (none if lost, two if duplicated).
The UDP proxy that applies it on loopback is :mod:`netem_proxy.proxy`.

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

import math
import re
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from functools import partial
from typing import Any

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


class _Tokens:
    """The words of a spec, read left to right."""

    def __init__(self, text: str) -> None:
        self.text, self.words, self.i = text, text.split(), 0

    def take(self) -> str | None:
        if self.i < len(self.words):
            self.i += 1
            return self.words[self.i - 1]
        return None

    def peek(self) -> str | None:
        return self.words[self.i] if self.i < len(self.words) else None

    def need(self, what: str) -> str:
        token = self.take()
        if token is None:
            raise self.error(f"{what} expected after {self.words[self.i - 1]!r}")
        return token

    def optional_percent(self, values: dict[str, Any], key: str) -> None:
        """``values[key]``: the next word when it is a percentage (a correlation, say)."""
        word = self.peek()
        if word is not None and _is_percent(word):
            self.i += 1
            values[key] = _percent(word, self.text)

    def error(self, reason: str) -> NetemError:
        return NetemError(f"netem spec {self.text!r}: {reason}")


def _delay(tokens: _Tokens, values: dict[str, Any]) -> None:
    """``delay D [J [C%]]``"""
    values["delay_s"] = _time(tokens.need("a delay"), tokens.text)
    jitter = tokens.peek()
    if jitter and re.match(r"[0-9.]", jitter) and not _is_percent(jitter):
        tokens.i += 1
        values["jitter_s"] = _time(jitter, tokens.text)
        tokens.optional_percent(values, "delay_correlation")


def _distribution(tokens: _Tokens, values: dict[str, Any]) -> None:
    """``distribution uniform|normal|pareto|paretonormal``"""
    name = tokens.need("a distribution").lower()
    if name not in DISTRIBUTIONS:
        raise tokens.error(f"distribution {name!r} is not one of {', '.join(DISTRIBUTIONS)}")
    values["distribution"] = name


def _loss(tokens: _Tokens, values: dict[str, Any]) -> None:
    """``loss [random] P [C%]`` or ``loss gemodel p [r [1-h [1-k]]]``"""
    kind = tokens.peek()
    if kind in ("random", "gemodel"):
        tokens.take()
    if kind == "gemodel":
        values["loss_model"] = "gemodel"
        p = _percent(tokens.need("p"), tokens.text)
        values["ge_p"] = p
        values["ge_r"] = 1.0 - p
        for key in ("ge_r", "ge_1h", "ge_1k"):
            tokens.optional_percent(values, key)
    elif kind == "state":
        raise tokens.error("'loss state' (4-state Markov) is not supported; use gemodel")
    else:
        values["loss_model"] = "random"
        values["loss"] = _percent(tokens.need("a loss percentage"), tokens.text)
        tokens.optional_percent(values, "loss_correlation")


def _chance(word: str, tokens: _Tokens, values: dict[str, Any]) -> None:
    """``duplicate P [C%]``, ``corrupt P [C%]``"""
    values[word] = _percent(tokens.need(f"a {word} percentage"), tokens.text)
    tokens.optional_percent(values, f"{word}_correlation")


def _reorder(tokens: _Tokens, values: dict[str, Any]) -> None:
    """``reorder P [C%] [gap N]``"""
    values["reorder"] = _percent(tokens.need("a reorder percentage"), tokens.text)
    tokens.optional_percent(values, "reorder_correlation")
    values["reorder_gap"] = 1
    if tokens.peek() == "gap":
        tokens.take()
        gap = tokens.need("a gap")
        if not gap.isdigit() or int(gap) < 1:
            raise tokens.error(f"gap {gap!r} must be a whole number >= 1")
        values["reorder_gap"] = int(gap)


def _rate(tokens: _Tokens, values: dict[str, Any]) -> None:
    """``rate R`` (bit, kbit, mbit, gbit; bps, kbps, mbps, gbps: bytes per second)"""
    token = tokens.need("a rate").lower()
    m = re.fullmatch(r"([0-9]*\.?[0-9]+)([a-z]+)", token)
    if not m or m.group(2) not in _RATE:
        raise tokens.error(f"{token!r} is not a rate (e.g. 1mbit, 100kbit)")
    values["rate_bps"] = float(m.group(1)) * _RATE[m.group(2)]


def _limit(tokens: _Tokens, values: dict[str, Any]) -> None:
    """``limit N``"""
    token = tokens.need("a packet count")
    if not token.isdigit() or int(token) < 1:
        raise tokens.error(f"limit {token!r} must be a whole number >= 1")
    values["limit"] = int(token)


def _steps(tokens: _Tokens, values: dict[str, Any]) -> None:
    """``steps N``"""
    token = tokens.need("a number of steps")
    if not token.isdigit():
        raise tokens.error(f"steps {token!r} must be a whole number")
    values["steps"] = int(token)


_KEYWORDS: dict[str, Callable[[_Tokens, dict[str, Any]], None]] = {
    "delay": _delay,
    "distribution": _distribution,
    "loss": _loss,
    "duplicate": partial(_chance, "duplicate"),
    "corrupt": partial(_chance, "corrupt"),
    "reorder": _reorder,
    "rate": _rate,
    "limit": _limit,
    "steps": _steps,
}
"""Each keyword of a spec and the reader of its arguments (into :class:`NetemSpec`'s fields)."""


def parse(text: str) -> NetemSpec:
    """A netem-style spec (see the module docstring) as a :class:`NetemSpec`; errors are clear."""
    tokens = _Tokens(text)
    values: dict[str, Any] = {"text": text}
    while (word := tokens.take()) is not None:
        keyword = _KEYWORDS.get(word.lower())
        if keyword is None:
            raise tokens.error(f"unknown word {word.lower()!r}")
        keyword(tokens, values)
    spec = NetemSpec(**values)
    if spec.reorder > 0 and spec.delay_s == 0:
        raise tokens.error("reorder needs a delay (as in netem)")
    # a jitter wider than the delay is allowed: negative draws are clamped at zero, as netem does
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
    pareto: float = ((1.0 - u) ** (-1.0 / a) - mean) / sd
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
    delays_s: list[float] = field(default_factory=list)  # drawn per released packet

    def as_dict(self) -> dict[str, Any]:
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
