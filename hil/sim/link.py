"""The command link of the in-process loop: :class:`DelayedLink`, the netem impairment between the
control stack and the actuator.

It is the same :class:`hil.core.netem.Impairment` the UDP proxy uses. Each torque command sent at
step ``k`` gets a netem delay draw (or is lost). At step ``j`` the actuator applies the newest
command that has arrived by ``t_j`` (the freshest, as the bench's receivers do), and holds the last
one otherwise. Delays are quantised up to whole steps of ``h``, as a real-time plant sees them: a
command arriving between ``t_{j-1}`` and ``t_j`` is used from step ``j``.

A link has two parts. Its draws are open-loop (they depend on no value of the loop):
:func:`first_arrival` gives, for the command sent at step ``k``, the step its first intact copy
arrives, and :class:`CommandArrivals` gives them for a range of steps (the batch draws a chunk
ahead). The selection is the compiled :func:`link_step` over a ring of the commands in flight
(``COMMAND_RING`` records) and the link's state (``LINK_STATE``): :class:`DelayedLink` and the
batch simulator (:mod:`hil.sim.batch`) call the same kernel.
"""

from __future__ import annotations

import heapq
import math

import numpy as np
from numba import njit

from hil.core.netem import Impairment, NetemError, NetemSpec, parse
from hil.io.protocol import CRC, SIZES, MessageType

# a COMMAND datagram with its CRC: the size that ``rate`` serialises and ``corrupt`` flips a bit of
COMMAND_DATAGRAM = bytes(SIZES[MessageType.COMMAND] + CRC.size)

# one slot of the ring of commands in flight: the command sent at a step (slot = step mod size)
# and the step its first intact copy arrives (-1: never)
COMMAND_RING = np.dtype([("command", np.float64, (3,)), ("arrival", np.int64)], align=True)
# the command applied now, and the step it was sent at (-1: none yet)
LINK_STATE = np.dtype([("applied", np.float64, (3,)), ("applied_step", np.int64)], align=True)


def command_ring(size: int, leading: tuple[int, ...] = ()) -> np.ndarray:
    """An empty ring of ``size`` slots (with ``leading`` axes: one ring per batch member)."""
    ring = np.zeros((*leading, size), COMMAND_RING)
    ring["arrival"] = -1
    return ring


def link_state(leading: tuple[int, ...] = (1,)) -> np.ndarray:
    """A link that has applied nothing yet."""
    state = np.zeros(leading, LINK_STATE)
    state["applied_step"] = -1
    return state


def grown_ring(ring: np.ndarray, size: int, step: int) -> np.ndarray:
    """``ring`` (last axis: the slots) with ``size`` slots at ``step``: each command sent in the
    last ``len`` steps moves to its send step's slot in the new ring."""
    old = ring.shape[-1]
    new = command_ring(size, ring.shape[:-1])
    for send in range(max(0, step - old), step):
        new[..., send % size] = ring[..., send % old]
    return new


def ring_needed(step: int, arrival: int) -> int:
    """The slots a ring needs for a command sent at ``step`` to stay until it arrives."""
    return arrival - step + 2


def arrival_step(step: int, due_s: float, t: float, step_s: float) -> int:
    """The step from which a command sent at ``step`` (time ``t``) and due at ``due_s`` is used."""
    return step + max(0, math.ceil((due_s - t) / step_s - 1e-9))


def first_arrival(impairment: Impairment, pending: list[int], step: int, t: float, step_s: float) -> int:
    """The step at which the command sent at ``step`` first arrives intact, -1 if never.

    Draws its netem fate from ``impairment`` (a corrupted copy is dropped, as the receiver's CRC
    drops it). ``pending`` (a heap) holds the arrival steps of every copy in flight, duplicates
    too, for netem's ``limit``."""
    while pending and pending[0] <= step:
        heapq.heappop(pending)
    impairment.queued = len(pending)  # not yet released at t
    first = -1
    for due, packet in impairment.schedule(COMMAND_DATAGRAM, t):
        if packet != COMMAND_DATAGRAM:
            continue  # corrupted: the CRC drops it
        arrival = arrival_step(step, due, t, step_s)
        heapq.heappush(pending, arrival)
        first = arrival if first < 0 else min(first, arrival)
    return first


@njit(cache=True)
def link_step(ring, state, step: int, command, arrival: int) -> None:
    """The command sent at ``step`` enters the ring with its ``arrival`` step; the newest command
    (by send step) arrived at ``step`` becomes ``state.applied`` if it is newer than the one applied.

    A duplicate or a late copy changes nothing: only a command's first arrival can make it the
    newest, so the ring keeps that one."""
    size = ring.shape[0]
    slot = step % size
    for i in range(3):
        ring[slot].command[i] = command[i]
    ring[slot].arrival = arrival
    newest = -1
    for q in range(size):
        send = step - ((slot - q) % size)
        if send >= 0 and ring[q].arrival == step and send > newest:
            newest = send
    if newest > state.applied_step:
        state.applied_step = newest
        for i in range(3):
            state.applied[i] = ring[newest % size].command[i]


@njit(cache=True)
def _link_block(ring, state, step: int, command, arrival: int) -> None:
    """:func:`link_step` for a block's one-element state record."""
    link_step(ring, state[0], step, command, arrival)


def plain(spec: NetemSpec, step_s: float) -> bool:
    """Delay and uniform jitter only, never up to the queue limit: the link's draws vectorise."""
    bare = NetemSpec(delay_s=spec.delay_s, jitter_s=spec.jitter_s, text=spec.text, limit=spec.limit)
    return spec == bare and math.ceil((spec.delay_s + spec.jitter_s) / step_s) + 2 < spec.limit


class CommandArrivals:
    """The open-loop draws of one command link: ``between(k0, k1)`` gives, for each command sent
    at steps ``k0 .. k1 - 1``, the step its first intact copy arrives (-1: never).

    Any netem spec: its own :class:`hil.core.netem.Impairment`, called per step through
    :func:`first_arrival` exactly as :class:`DelayedLink` calls it. A plain delay with uniform
    jitter (the common case, see :func:`plain`): the same draws vectorised, the ones ``Impairment``
    makes (five at construction, then one per packet when it jitters)."""

    def __init__(self, spec: NetemSpec, seed: int, step_s: float) -> None:
        self.h = step_s
        self.delay, self.jitter = spec.delay_s, spec.jitter_s
        self.vectorised = plain(spec, step_s)
        if self.vectorised:
            self.rng = np.random.default_rng(seed)
            self.rng.random(5)
        else:
            self.impairment = Impairment(spec, seed)
            self.pending: list[int] = []

    def between(self, k0: int, k1: int) -> np.ndarray:
        if not self.vectorised:
            return np.array(
                [first_arrival(self.impairment, self.pending, k, k * self.h, self.h) for k in range(k0, k1)],
                dtype=np.int64,
            )
        steps = np.arange(k0, k1, dtype=np.int64)
        t = steps * self.h
        if self.jitter > 0:
            u = self.rng.random(k1 - k0)
            value = np.maximum(0.0, self.delay + self.jitter * (2.0 * u - 1.0))
        else:
            value = np.full(k1 - k0, self.delay)
        due = t + value
        return steps + np.maximum(0, np.ceil((due - t) / self.h - 1e-9)).astype(np.int64)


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
        self.pending: list[int] = []  # arrival steps of the copies in flight (a heap)
        self.ring = command_ring(2)
        self.state = link_state()
        self.step = 0

    @property
    def applied(self) -> np.ndarray:
        return self.state[0]["applied"]

    @property
    def applied_step(self) -> int:
        return int(self.state[0]["applied_step"])

    def deliver(self, t: float, commanded: np.ndarray) -> np.ndarray:
        k = self.step
        self.step += 1
        arrival = first_arrival(self.impairment, self.pending, k, t, self.h)
        if ring_needed(k, arrival) > self.ring.shape[-1]:
            self.ring = grown_ring(self.ring, max(ring_needed(k, arrival), 2 * self.ring.shape[-1]), k)
        _link_block(self.ring, self.state, k, np.asarray(commanded, float), arrival)
        return self.actuator.deliver(t, self.applied.copy())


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
