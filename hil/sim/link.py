"""The command link of the in-process loop: :class:`DelayedLink`, the netem impairment between the
control stack and the actuator.

It is the same :class:`hil.core.netem.Impairment` the UDP proxy uses. Each torque command sent at
step ``k`` gets a netem delay draw (or is lost). At step ``j`` the actuator applies the newest
command that has arrived by ``t_j`` (the freshest, as the bench's receivers do), and holds the last
one otherwise. Delays are quantised up to whole steps of ``h``, as a real-time plant sees them: a
command arriving between ``t_{j-1}`` and ``t_j`` is used from step ``j``.
"""

from __future__ import annotations

import math

import numpy as np

from hil.core.netem import Impairment, NetemError, parse
from hil.io.protocol import CRC, SIZES, MessageType

# a COMMAND datagram with its CRC: the size that ``rate`` serialises and ``corrupt`` flips a bit of
COMMAND_DATAGRAM = bytes(SIZES[MessageType.COMMAND] + CRC.size)


class DelayedLink:
    """An actuator behind an impaired command link (same interface as the actuator it wraps).

    Any netem spec applies (:class:`hil.core.netem.Impairment`, the proxy's own): a lost command never
    arrives; a corrupted copy is dropped, as the receiver's CRC check drops it; a duplicate changes
    nothing (the newest command by send step is applied once); ``rate`` serialises a COMMAND
    datagram's bytes; ``limit`` counts the commands in flight.
    """

    def __init__(self, actuator, impairment: Impairment, step_s: float) -> None:
        self.actuator = actuator
        self.schedule = actuator.schedule
        self.impairment = impairment
        self.h = step_s
        self.reset()

    def reset(self) -> None:
        self.actuator.reset()
        self.in_flight: list[tuple[int, int, np.ndarray]] = []  # (arrival step, send step, command)
        self.applied = np.zeros(3)
        self.applied_step = -1
        self.step = 0

    def deliver(self, t: float, commanded: np.ndarray) -> np.ndarray:
        k = self.step
        self.step += 1
        self.impairment.queued = sum(1 for c in self.in_flight if c[0] > k)  # not yet released at t
        for due, packet in self.impairment.schedule(COMMAND_DATAGRAM, t):
            if packet != COMMAND_DATAGRAM:
                continue  # corrupted: the CRC drops it
            arrival = k + max(0, math.ceil((due - t) / self.h - 1e-9))
            self.in_flight.append((arrival, k, np.asarray(commanded, float).copy()))
        arrived = [c for c in self.in_flight if c[0] <= k]
        if arrived:
            newest = max(arrived, key=lambda c: c[1])
            if newest[1] > self.applied_step:
                self.applied_step, self.applied = newest[1], newest[2]
            self.in_flight = [c for c in self.in_flight if c[0] > k]
        return self.actuator.deliver(t, self.applied)


def link_spec_text(delay_ms: float, jitter_ms: float) -> str:
    """The netem text of a command link with ``delay_ms`` and a uniform ``jitter_ms`` ("" for none)."""
    if jitter_ms:
        return f"delay {delay_ms}ms {jitter_ms}ms"
    return f"delay {delay_ms}ms" if delay_ms else ""


def command_link_text(delay_ms: float, jitter_ms: float, netem: str = "") -> str:
    """The netem text of a case's command link: the delay and uniform jitter, then ``netem``.
    A :class:`hil.core.netem.NetemError` names the spec and the reason when it cannot be run in
    process: a malformed spec, a lockstep ``steps N``, or two delays."""
    words = netem.lower().split()
    if (delay_ms or jitter_ms) and "delay" in words:
        raise NetemError(
            f"netem spec {netem!r} has a delay of its own; delay_ms and jitter_ms must then be 0"
        )
    text = " ".join(t for t in (link_spec_text(delay_ms, jitter_ms), netem.strip()) if t)
    if parse(text).steps is not None:  # and parse names any malformed word
        raise NetemError(
            f"netem spec {netem!r}: 'steps N' is the bench's lockstep delay; "
            "a scenario's actuation_delay_steps is the in-process one"
        )
    return text


