"""Prescribed performance: performance functions, the error transformation and the funnel.

* :class:`FiniteTimePerformance` is the finite-time function ``F(t)`` of paper (26), used by FPBSMC.
* :class:`ExponentialPerformance` is ``rho(t)`` of the PBC baseline, paper (57).
* :func:`transform_error` is the transformation (28)-(34) with the derivatives of ``kappa`` and
  ``gamma`` that the FPBSMC law (53) needs (SPEC section 4).
* :class:`Funnel` holds one performance profile per axis and the project's defined behaviour on a
  funnel breach (SPEC section 9), see :class:`Funnel`.
* :func:`finite_time_value` and :func:`exponential_value` are the same two functions compiled, at
  one instant: the compiled control step (:mod:`hil.core.controllers.compiled`) evaluates its
  funnel with them, and the metrics (:mod:`hil.sim.metrics`) judge every run against ``F(t)`` of
  (26) without resets with the first.

The classes broadcast over numpy arrays (per axis, and over a leading batch axis).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numba import njit

# Floor on r = (Tf - t)/Tf when evaluating d2F/dt2 ~ r^(k-2). For v < 1/2, k - 2 < 0 and the exact
# second derivative is unbounded (but integrable) as t -> Tf. Sampled times never reach r = 0 with
# t < Tf except through rounding; the floor keeps the value finite there.
_R_FLOOR = 1e-9

BreachPolicy = Literal["reset", "clamp"]


@dataclass(frozen=True)
class PerformanceValue:
    """A performance bound and its first two time derivatives at one instant."""

    value: np.ndarray | float
    rate: np.ndarray | float
    acceleration: np.ndarray | float


@dataclass(frozen=True)
class FiniteTimePerformance:
    """Finite-time performance function, paper (26).

    ``F(t) = ((Tf - t)/Tf)^(1/(1-v)) (F0 - F_Tf) + F_Tf`` for ``t < Tf``, ``F_Tf`` after;
    ``dF/dt = -(k/Tf) r^(k-1) (F0 - F_Tf)``, ``d2F/dt2 = (k(k-1)/Tf^2) r^(k-2) (F0 - F_Tf)``,
    ``r = (Tf - t)/Tf``, ``k = 1/(1-v)``. ``initial`` may be an array (one per axis).
    """

    initial: np.ndarray | float  # F0 (Table I/II: P0)
    final: float  # F_Tf (Table I/II: P_Tf)
    settling_time: float  # Tf
    shape: float  # v, 0 < v < 1

    def __post_init__(self) -> None:
        if not (np.all(np.asarray(self.initial) > self.final) and self.final > 0):
            raise ValueError("finite-time performance needs F0 > F_Tf > 0")
        if not (self.settling_time > 0 and 0 < self.shape < 1):
            raise ValueError("finite-time performance needs Tf > 0 and 0 < v < 1")

    def __call__(self, t: float | np.ndarray) -> PerformanceValue:
        k = 1.0 / (1.0 - self.shape)
        tf = self.settling_time
        span = np.asarray(self.initial) - self.final
        t = np.asarray(t, dtype=float)
        before = t < tf
        r = np.clip((tf - t) / tf, _R_FLOOR, 1.0)
        value = np.where(before, r**k * span + self.final, self.final)
        rate = np.where(before, -(k / tf) * r ** (k - 1.0) * span, 0.0)
        acceleration = np.where(before, (k * (k - 1.0) / tf**2) * r ** (k - 2.0) * span, 0.0)
        return PerformanceValue(value[()], rate[()], acceleration[()])

    def restarted(self, initial: np.ndarray) -> FiniteTimePerformance:
        return FiniteTimePerformance(initial, self.final, self.settling_time, self.shape)


@dataclass(frozen=True)
class ExponentialPerformance:
    """Exponential performance function of the PBC baseline, paper (57).

    ``rho(t) = (rho0 - rho_inf) exp(-l2 t) + rho_inf``. ``initial`` may be an array.
    """

    initial: np.ndarray | float  # rho0
    final: float  # rho_inf
    rate_constant: float  # l2

    def __post_init__(self) -> None:
        if not (np.all(np.asarray(self.initial) > self.final) and self.final > 0 and self.rate_constant > 0):
            raise ValueError("exponential performance needs rho0 > rho_inf > 0 and l2 > 0")

    def __call__(self, t: float | np.ndarray) -> PerformanceValue:
        t = np.asarray(t, dtype=float)
        decay = (np.asarray(self.initial) - self.final) * np.exp(-self.rate_constant * t)
        return PerformanceValue(
            (decay + self.final)[()],
            (-self.rate_constant * decay)[()],
            (self.rate_constant**2 * decay)[()],
        )

    def restarted(self, initial: np.ndarray) -> ExponentialPerformance:
        return ExponentialPerformance(initial, self.final, self.rate_constant)


Performance = FiniteTimePerformance | ExponentialPerformance


@njit(cache=True)
def finite_time_value(
    t: float, initial: float, final: float, settling_time: float, shape: float
) -> tuple[float, float, float]:
    """``F, dF/dt, d2F/dt2`` of the finite-time function (26) at ``t``, as
    :class:`FiniteTimePerformance` (``r`` floored at ``_R_FLOOR``); ``F_Tf, 0, 0`` from ``Tf`` on."""
    k = 1.0 / (1.0 - shape)
    span = initial - final
    r = min(max((settling_time - t) / settling_time, _R_FLOOR), 1.0)
    if t < settling_time:
        return (
            r**k * span + final,
            -(k / settling_time) * r ** (k - 1.0) * span,
            (k * (k - 1.0) / settling_time**2) * r ** (k - 2.0) * span,
        )
    return final, 0.0, 0.0


@njit(cache=True)
def exponential_value(
    t: float, initial: float, final: float, rate_constant: float
) -> tuple[float, float, float]:
    """``rho, drho/dt, d2rho/dt2`` of the PBC's exponential function (57) at ``t``, as
    :class:`ExponentialPerformance`."""
    decay = (initial - final) * math.exp(-rate_constant * t)
    return decay + final, -rate_constant * decay, rate_constant**2 * decay


@dataclass(frozen=True)
class TransformedError:
    """Outputs of the error transformation (28)-(34), per axis."""

    epsilon: np.ndarray  # transformed error eps = T(e/F)
    epsilon_rate: np.ndarray  # d eps/dt = kappa (de/dt - e gamma)            (29)
    kappa: np.ndarray  # (dT/de') / F                                          (34)
    gamma: np.ndarray  # (dF/dt) / F                                           (34)
    kappa_rate: np.ndarray  # d kappa / dt
    gamma_rate: np.ndarray  # d gamma / dt
    breached: np.ndarray  # True where e/F reached its bound (clamped, or the funnel was reset)


def bound_limits(upper_branch: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Magnitudes ``(lower, upper)`` of the normalised bounds of (25).

    ``e(0) >= 0`` (upper branch): ``-sigma < e' < 1``; ``e(0) < 0``: ``-1 < e' < sigma``.
    """
    lower = np.where(upper_branch, sigma, 1.0)
    upper = np.where(upper_branch, 1.0, sigma)
    return lower, upper


def transform_error(
    error: np.ndarray,
    error_rate: np.ndarray,
    bound: PerformanceValue,
    upper_branch: np.ndarray,
    sigma: float = 1.0,
    breach_margin: float = 1e-3,
) -> TransformedError:
    """Transformed error and its derivative terms, paper (28)-(34), SPEC section 4.

    With ``e' = e/F`` inside ``(-lo, hi)`` (see :func:`bound_limits`) the transformation is
    ``eps = ln((lo + e')/lo) - ln((hi - e')/hi)``, which is (28) for both signs of ``e(0)``;
    ``dT/de' = 1/(lo + e') + 1/(hi - e')``, ``kappa = (dT/de')/F``, ``gamma = (dF/dt)/F``,
    ``dkappa/dt = (d2T/de'2)(de'/dt)/F - kappa gamma``, ``dgamma/dt = (d2F/dt2)/F - gamma^2``.
    Outside ``breach_margin`` (a fraction of the bound width) of its bounds, ``e'`` is clamped and
    ``breached`` is set, so every output stays finite.
    """
    lo, hi = bound_limits(upper_branch, sigma)
    f, df, d2f = bound.value, bound.rate, bound.acceleration
    normalised = error / f
    pad = breach_margin * (lo + hi)
    clamped = np.clip(normalised, -lo + pad, hi - pad)
    breached = clamped != normalised
    a = lo + clamped
    b = hi - clamped
    epsilon = np.log(a / lo) - np.log(b / hi)
    d_t = 1.0 / a + 1.0 / b  # dT/de'
    d2_t = -1.0 / a**2 + 1.0 / b**2  # d2T/de'^2
    gamma = df / f
    kappa = d_t / f
    drift = error_rate - error * gamma  # de/dt - e gamma
    normalised_rate = drift / f  # de'/dt
    return TransformedError(
        epsilon=epsilon,
        epsilon_rate=kappa * drift,
        kappa=kappa,
        gamma=np.broadcast_to(gamma, np.shape(error)),
        kappa_rate=d2_t * normalised_rate / f - kappa * gamma,
        gamma_rate=np.broadcast_to(d2f / f - gamma**2, np.shape(error)),
        breached=breached,
    )


class Funnel:
    """A per-axis prescribed-performance funnel with a defined breach behaviour (SPEC 9).

    The branch of (25) is fixed per axis by the sign of the first error. On a breach (``|e'|``
    within ``breach_margin`` of its bound):

    * ``"reset"`` (default): the funnel of that axis restarts at the current time from the width
      that puts the error at ``reset_fraction`` of its bound, then decays again to the final width
      (the paper's "relaxation of the boundary" in its HIL test, made explicit);
    * ``"clamp"``: ``e'`` is clamped inside the bound and the laws go on at the clamped point.

    Both flag the breach; the transformed error, its derivatives and the torque stay finite.
    """

    def __init__(
        self,
        profile: Performance,
        sigma: float,
        breach_margin: float,
        policy: BreachPolicy = "reset",
        reset_fraction: float = 0.5,
    ) -> None:
        self.profile, self.sigma, self.margin = profile, sigma, breach_margin
        self.policy, self.reset_fraction = policy, reset_fraction
        self.reset()

    def reset(self) -> None:
        self.upper_branch: np.ndarray | None = None
        self._origin = np.zeros(3)
        self._current = self.profile.restarted(np.full(3, float(np.max(self.profile.initial))))
        self.breach_count = 0

    def bound(self, t: float) -> PerformanceValue:
        return self._current(t - self._origin)

    def evaluate(
        self, t: float, error: np.ndarray, error_rate: np.ndarray
    ) -> tuple[TransformedError, np.ndarray]:
        """Transformed error terms and the funnel width per axis at ``t``."""
        if self.upper_branch is None:
            self.upper_branch = error >= 0.0
        bound = self.bound(t)
        lo, hi = bound_limits(self.upper_branch, self.sigma)
        normalised = error / bound.value
        pad = self.margin * (lo + hi)
        breach = (normalised <= -lo + pad) | (normalised >= hi - pad)
        if breach.any() and self.policy == "reset":
            side = np.where(normalised > 0, hi, lo)
            width = np.abs(error) / (self.reset_fraction * side)
            initial = np.where(breach, np.maximum(width, 1.01 * self.profile.final), self._current.initial)
            self._origin = np.where(breach, t, self._origin)
            self._current = self._current.restarted(initial)
            bound = self.bound(t)
        if breach.any():
            self.breach_count += int(breach.sum())
        terms = transform_error(error, error_rate, bound, self.upper_branch, self.sigma, self.margin)
        terms = TransformedError(**{**terms.__dict__, "breached": breach | terms.breached})
        return terms, np.broadcast_to(bound.value, (3,))
