"""Reference signals ``x1d`` with their first two derivatives (SPEC section 7, section 8).

* :class:`TrackingDifferentiatorStep` passes a step through Han's tracking differentiator.
* :class:`SinusoidReference`, ``A sin(w t + phase) + offset`` (IV-B1, IV-B2).
* :class:`ChirpReference`, a linear chirp with linearly varying amplitude (IV-B3; E4: our choice).

Each reference acts on the axes in ``axes_mask`` and is zero on the others.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit


@dataclass(frozen=True)
class ReferenceSample:
    """Desired attitude ``x1d`` and its derivatives, per axis."""

    attitude: np.ndarray
    rate: np.ndarray
    acceleration: np.ndarray


@njit(cache=True)
def fhan(x1: float, x2: float, speed: float, filter_factor: float) -> float:
    """Han's time-optimal synthesis function ``fhan(x1, x2, r, h0)`` (SPEC section 7).

    Compiled, so that the batch simulator (:mod:`hil.sim.batch`) calls this very function."""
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


class TrackingDifferentiatorStep:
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
        self.mask = np.asarray(axes_mask, dtype=float)
        self.reset()

    def reset(self) -> None:
        self._v1 = 0.0
        self._v2 = 0.0
        self._k = 0

    def _target(self, t: float) -> float:
        return self.final if t >= self.start else 0.0

    def sample(self, t: float) -> ReferenceSample:
        while (self._k + 0.5) * self.h <= t:
            t_k = self._k * self.h
            f = fhan(self._v1 - self._target(t_k), self._v2, self.speed, self.filter_factor)
            self._v1, self._v2 = self._v1 + self.h * self._v2, self._v2 + self.h * f
            self._k += 1
        f = fhan(self._v1 - self._target(t), self._v2, self.speed, self.filter_factor)
        return ReferenceSample(self._v1 * self.mask, self._v2 * self.mask, f * self.mask)


class SinusoidReference:
    """``x1d = A sin(w t + phase) + offset`` on the masked axes (E3: ``phase = -0.15`` rad)."""

    def __init__(
        self, amplitude_rad: float, frequency_rad_s: float, phase_rad: float, offset_rad: float, axes_mask
    ) -> None:
        self.a, self.w, self.phase, self.offset = amplitude_rad, frequency_rad_s, phase_rad, offset_rad
        self.mask = np.asarray(axes_mask, dtype=float)

    def reset(self) -> None:
        pass

    def sample(self, t: float) -> ReferenceSample:
        x, dx, ddx = sinusoid(self.a, self.w, self.phase, self.offset, t)
        return ReferenceSample(x * self.mask, dx * self.mask, ddx * self.mask)


class ChirpReference:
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
        axes_mask,
    ) -> None:
        self.a0, self.a1 = amplitude_start_rad, amplitude_end_rad
        self.w0, self.w1 = frequency_start_rad_s, frequency_end_rad_s
        self.sweep = sweep_s
        self.mask = np.asarray(axes_mask, dtype=float)

    def reset(self) -> None:
        pass

    def sample(self, t: float) -> ReferenceSample:
        x, dx, ddx = chirp(self.a0, self.a1, self.w0, self.w1, self.sweep, t)
        return ReferenceSample(x * self.mask, dx * self.mask, ddx * self.mask)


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
