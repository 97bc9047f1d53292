"""Reference signals ``x1d`` with their first two derivatives (SPEC section 7, section 8).

* :class:`TrackingDifferentiatorStep` passes a step through Han's tracking differentiator.
* :class:`SinusoidReference`, ``A sin(w t + phase) + offset`` (IV-B1, IV-B2).
* :class:`ChirpReference`, a linear chirp with linearly varying amplitude (IV-B3; E4: our choice).

Each reference acts on the axes in ``axes_mask`` and is zero on the others. All three are one
compiled kernel, :func:`reference_sample`, over a parameter record (``REFERENCE_PARAMETERS``) and a
state record (``REFERENCE_STATE``, the TD's): the blocks here call it once per sample, the batch
simulator once per member and step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
RecordArray = NDArray[np.void]  # records of a structured dtype; one of them is an ``np.record``


@dataclass(frozen=True)
class ReferenceSample:
    """Desired attitude ``x1d`` and its derivatives, per axis."""

    attitude: np.ndarray
    rate: np.ndarray
    acceleration: np.ndarray


@njit(cache=True)
def fhan(x1: float, x2: float, speed: float, filter_factor: float) -> float:
    """Han's time-optimal synthesis function ``fhan(x1, x2, r, h0)`` (SPEC section 7).

    Compiled: the reference kernel :func:`reference_sample` calls it."""
    d = speed * filter_factor
    d0 = filter_factor * d
    y = x1 + filter_factor * x2
    a0 = math.sqrt(d * d + 8.0 * speed * abs(y))
    if abs(y) > d0:
        a = x2 + 0.5 * (a0 - d) * math.copysign(1.0, y)
    else:
        a = x2 + y / filter_factor
    if abs(a) > d:
        return -speed * math.copysign(1.0, a)
    return -speed * a / d


# --- the compiled reference: one kernel over a parameter record and a state record ----------------

STEP, SINUSOID, CHIRP = 0, 1, 2  # reference kinds

REFERENCE_PARAMETERS = np.dtype(
    [
        ("kind", np.int64),  # STEP (through the TD), SINUSOID or CHIRP
        ("axes_mask", np.float64, (3,)),  # the reference acts on these axes and is zero on the others
        # STEP: a step of ``final`` at ``start``, smoothed by Han's TD of step ``td_step``, speed
        # factor ``speed`` (r) and filter factor ``filter_factor`` (h0)
        ("final", np.float64),
        ("start", np.float64),
        ("td_step", np.float64),
        ("speed", np.float64),
        ("filter_factor", np.float64),
        # SINUSOID: amplitude sin(frequency t + phase) + offset; CHIRP: amplitude to amplitude_end,
        # frequency to frequency_end over sweep
        ("amplitude", np.float64),
        ("frequency", np.float64),
        ("phase", np.float64),
        ("offset", np.float64),
        ("amplitude_end", np.float64),
        ("frequency_end", np.float64),
        ("sweep", np.float64),
    ],
    align=True,
)
# the TD's state: v1 (x1d), v2 (dx1d/dt) and the index of the next TD step
REFERENCE_STATE = np.dtype([("v1", np.float64), ("v2", np.float64), ("step", np.int64)], align=True)


@njit(cache=True)
def _td_advance(p: np.record, state: np.record, t: float) -> float:
    """Advance Han's discrete TD (SPEC 7) through every step ``t_k`` with ``(k + 1/2) h <= t``;
    return ``fhan`` at ``t`` (the output's ``d2x1d/dt2``)."""
    h = p.td_step
    while (state.step + 0.5) * h <= t:
        t_k = state.step * h
        target = p.final if t_k >= p.start else 0.0
        f = fhan(state.v1 - target, state.v2, p.speed, p.filter_factor)
        v1 = state.v1 + h * state.v2
        state.v2 = state.v2 + h * f
        state.v1 = v1
        state.step += 1
    target = p.final if t >= p.start else 0.0
    return fhan(state.v1 - target, state.v2, p.speed, p.filter_factor)


@njit(cache=True)
def reference_sample(p: np.record, state: np.record, t: float, out: FloatArray) -> None:
    """``x1d, dx1d/dt, d2x1d/dt2`` at ``t`` on the masked axes into the rows of ``out`` (3, 3): the
    TD step (SPEC 7), the sinusoid or the chirp of record ``p``; advances the TD's ``state``.

    The one definition of the references: the blocks below and the batch simulator
    (:mod:`hil.sim.batch`) call it."""
    if p.kind == STEP:
        f = _td_advance(p, state, t)
        x, dx, ddx = state.v1, state.v2, f
    elif p.kind == SINUSOID:
        x, dx, ddx = sinusoid(p.amplitude, p.frequency, p.phase, p.offset, t)
    else:
        x, dx, ddx = chirp(p.amplitude, p.amplitude_end, p.frequency, p.frequency_end, p.sweep, t)
    for i in range(3):
        out[0, i] = x * p.axes_mask[i]
        out[1, i] = dx * p.axes_mask[i]
        out[2, i] = ddx * p.axes_mask[i]


@njit(cache=True)
def _sample_block(parameters: RecordArray, state: RecordArray, t: float, out: FloatArray) -> None:
    """:func:`reference_sample` for a block's one-element records (a Python call passes arrays)."""
    reference_sample(parameters[0], state[0], t, out)


class _CompiledReference:
    """A reference block over the kernel :func:`reference_sample`: ``sample(t)`` and ``reset()``."""

    def __init__(self, kind: int, axes_mask: ArrayLike, **fields: float) -> None:
        self.mask = np.asarray(axes_mask, dtype=float)
        self.parameters = np.zeros(1, REFERENCE_PARAMETERS)
        self.parameters["kind"] = kind
        self.parameters["axes_mask"] = self.mask
        for name, value in fields.items():
            self.parameters[name] = value
        self.state = np.zeros(1, REFERENCE_STATE)

    def reset(self) -> None:
        self.state[:] = np.zeros(1, REFERENCE_STATE)

    def sample(self, t: float) -> ReferenceSample:
        """``x1d`` and its derivatives at ``t``: a sample of its own (three rows of a new array)."""
        out = np.empty((3, 3))
        _sample_block(self.parameters, self.state, float(t), out)
        return ReferenceSample(out[0], out[1], out[2])

    def sample_into(self, t: float, out: FloatArray) -> FloatArray:
        """The same values written into the caller's ``out`` (3, 3): rows ``x1d``, ``dx1d/dt``,
        ``d2x1d/dt2``; no allocation (a loop that samples every step can reuse one buffer)."""
        _sample_block(self.parameters, self.state, float(t), out)
        return out


class TrackingDifferentiatorStep(_CompiledReference):
    """A step of height ``final_rad`` at ``start_s`` smoothed by Han's discrete TD.

    ``v1(k+1) = v1 + h v2``, ``v2(k+1) = v2 + h fhan(v1 - v, v2, r, h0)`` with step ``h``; the
    output at ``t_k`` is ``(v1, v2, fhan)``. Reading (SPEC 7): speed factor ``r = 20``, filter
    factor ``h0 = 5 h``. Sampling must move forward in time; the TD advances internally.
    """

    def __init__(
        self,
        final_rad: float,
        step_s: float,
        axes_mask: np.ndarray,
        speed_factor: float = 20.0,
        filter_steps: float = 5.0,
        start_s: float = 0.0,
    ) -> None:
        self.final = final_rad
        self.h = step_s
        self.speed = speed_factor
        self.filter_factor = filter_steps * step_s
        self.start = start_s
        super().__init__(
            STEP, axes_mask, final=final_rad, start=start_s, td_step=step_s, speed=speed_factor,
            filter_factor=self.filter_factor,
        )  # fmt: skip


class SinusoidReference(_CompiledReference):
    """``x1d = A sin(w t + phase) + offset`` on the masked axes (E3: ``phase = -0.15`` rad)."""

    def __init__(
        self,
        amplitude_rad: float,
        frequency_rad_s: float,
        phase_rad: float,
        offset_rad: float,
        axes_mask: ArrayLike,
    ) -> None:
        self.a, self.w, self.phase, self.offset = amplitude_rad, frequency_rad_s, phase_rad, offset_rad
        super().__init__(
            SINUSOID, axes_mask, amplitude=amplitude_rad, frequency=frequency_rad_s, phase=phase_rad,
            offset=offset_rad,
        )  # fmt: skip


class ChirpReference(_CompiledReference):
    """Linear chirp with linear amplitude ramp over ``sweep_s`` (IV-B3; E4: our reading).

    ``x1d = A(t) sin(phi(t))`` with ``A(t) = A0 + (A1 - A0) t/T`` and
    ``phi(t) = w0 t + (w1 - w0) t^2 / (2T)`` (instantaneous frequency from ``w0`` to ``w1``).
    After ``T`` the amplitude and frequency stay at ``A1``, ``w1``.
    """

    def __init__(
        self,
        amplitude_start_rad: float,
        amplitude_end_rad: float,
        frequency_start_rad_s: float,
        frequency_end_rad_s: float,
        sweep_s: float,
        axes_mask: ArrayLike,
    ) -> None:
        self.a0, self.a1 = amplitude_start_rad, amplitude_end_rad
        self.w0, self.w1 = frequency_start_rad_s, frequency_end_rad_s
        self.sweep = sweep_s
        super().__init__(
            CHIRP, axes_mask, amplitude=amplitude_start_rad, amplitude_end=amplitude_end_rad,
            frequency=frequency_start_rad_s, frequency_end=frequency_end_rad_s, sweep=sweep_s,
        )  # fmt: skip


@njit(cache=True)
def sinusoid(a: float, w: float, phase: float, offset: float, t: float) -> tuple[float, float, float]:
    """``A sin(w t + phase) + offset`` and its two derivatives at ``t``."""
    angle = w * t + phase
    s, c = math.sin(angle), math.cos(angle)
    return a * s + offset, a * w * c, -a * w * w * s


@njit(cache=True)
def chirp(a0: float, a1: float, w0: float, w1: float, sweep: float, t: float) -> tuple[float, float, float]:
    """The chirp of :class:`ChirpReference` and its two derivatives at ``t``."""
    T = sweep
    if t <= T:
        amp, damp = a0 + (a1 - a0) * t / T, (a1 - a0) / T
        phi = w0 * t + 0.5 * (w1 - w0) * t * t / T
        dphi = w0 + (w1 - w0) * t / T
        ddphi = (w1 - w0) / T
    else:
        amp, damp = a1, 0.0
        phi = w0 * T + 0.5 * (w1 - w0) * T + w1 * (t - T)
        dphi, ddphi = w1, 0.0
    s, c = math.sin(phi), math.cos(phi)
    x = amp * s
    dx = damp * s + amp * dphi * c
    ddx = 2.0 * damp * dphi * c + amp * (ddphi * c - dphi * dphi * s)
    return x, dx, ddx
