"""Sliding mode disturbance observer (SMDO), paper (9)-(20), SPEC section 3.

With ``x2`` the measured rate and ``tau`` the commanded torque, the observer states are ``delta``
and ``s1``:

    e         = delta - x2
    s         = alpha1 e + de/dt + beta1 sig^(p1/q1)(e)                            (16)
    ds1/dt    = -m s - n sign(s)                                                   (17)
    ddelta/dt = Ip^-1 (-x2 x (Ip x2) + tau) - alpha1 e - beta1 sig^(p1/q1)(e) + s1 (19)
    D_hat     = Ip s1                                                              (20)

``de/dt`` needs the angular acceleration, which the paper does not say how it obtains (E4). Our
choice: a backward difference of ``e`` over one step, i.e. the measured rate's change over the step
(the mean acceleration under RK4 with the torque held). Then ``s_k = s1_{k-1} - Ip^-1 D + O(h)``,
as SPEC's check ``s = s1 - Ip^-1 D`` requires, one step late. States are integrated by forward
Euler at the control step.

**Across a gap** (``dt`` of several control steps: states lost or refused, a stalled host), forward
Euler over the whole ``dt`` is far outside its stable step: after a 100-step gap ``D_hat`` jumps
to about 150 times its chattering level. With ``max_step_s`` (the control step; the scenario's
``step_s``), ``dt`` is split into :func:`substeps` equal steps no longer than it, each with the
latest measured rate and the torque held over the gap (what the servos did). A ``dt`` of one step
is one step: the result is bit for bit the same as without substepping.

A step that would leave ``delta``, ``s1``, ``e`` or ``D_hat`` non-finite (an absurd rate or
torque, or an estimate grown past what a float holds) restarts the observer at that measurement
instead, as at its first step (``D_hat = 0``; counted in ``resets``): its state is never
non-finite. The compiled stack does the same (:mod:`hil.core.controllers.compiled`).

Measured property of this discrete form: the sign law makes ``s1`` chatter by about ``n h`` per
step, so ``D_hat`` chatters by about ``n h Ip`` on every axis, disturbed or not (3.2e3 N m in yaw,
1.1e4 N m in roll for the heavy set at ``n = 80``, ``h = 1 ms``), with no bias
(tests/test_observer.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated

import numpy as np
from annotated_types import Gt
from pydantic import ConfigDict

from hil.core.switching import sig_power
from hil.core.vectors import cross


def substeps(dt: float, max_step_s: float | None) -> int:
    """How many equal Euler steps integrate ``dt``: one, unless ``dt`` is more than ``max_step_s``
    (a relative 1e-9 of rounding allowed, so that ``n h`` is ``n`` steps of ``h``)."""
    if max_step_s is None or max_step_s <= 0.0 or not dt > max_step_s:
        return 1
    return max(1, math.ceil(dt / max_step_s - 1e-9))


@dataclass(frozen=True)
class ObserverGains:
    """SMDO gains, Table II: ``alpha1 1, beta1 1, p1 13, q1 9, m 1, n 80 (60 under fault d)``."""

    __pydantic_config__ = ConfigDict(extra="forbid", strict=True)

    alpha1: Annotated[float, Gt(0)] = 1.0
    beta1: Annotated[float, Gt(0)] = 1.0
    p1: Annotated[int, Gt(0)] = 13
    q1: Annotated[int, Gt(0)] = 9
    m: Annotated[float, Gt(0)] = 1.0
    n: Annotated[float, Gt(0)] = 80.0

    def __post_init__(self) -> None:
        if self.p1 % 2 == 0 or self.q1 % 2 == 0 or not (1 < self.p1 / self.q1 < 2):
            raise ValueError("SMDO needs p1, q1 odd with 1 < p1/q1 < 2")


class SlidingModeDisturbanceObserver:
    """Discrete SMDO; one :meth:`update` per control step, before the control law runs."""

    def __init__(self, gains: ObserverGains, inertia: np.ndarray, max_step_s: float | None = None) -> None:
        self.gains = gains
        self.max_step_s = max_step_s  # a longer dt is integrated in substeps (module docstring)
        self.inertia = np.asarray(inertia, dtype=float)
        self.inverse_inertia = np.linalg.inv(self.inertia)
        self.resets = 0
        self.reset()

    def reset(self) -> None:
        self.delta: np.ndarray | None = None
        self.s1 = np.zeros(3)
        self._error = np.zeros(3)
        self._rate = np.zeros(3)
        self.surface = np.zeros(3)

    @property
    def estimate(self) -> np.ndarray:
        """Lumped disturbance torque estimate ``D_hat = Ip s1`` (20)."""
        return self.inertia @ self.s1

    def update(self, rate: np.ndarray, previous_torque: np.ndarray, dt: float) -> np.ndarray:
        """Take the rate measured now and the torque commanded over the last step (held over a gap);
        return ``D_hat``. A ``dt`` longer than ``max_step_s`` is integrated in :func:`substeps`."""
        n = substeps(dt, self.max_step_s)
        with np.errstate(over="ignore", invalid="ignore"):  # an overflow restarts the observer
            for _ in range(n):  # dt / 1 is dt, bit for bit
                estimate = self._update(rate, previous_torque, dt / n)
            return estimate

    def _update(self, rate: np.ndarray, previous_torque: np.ndarray, dt: float) -> np.ndarray:
        g = self.gains
        rate = np.asarray(rate, dtype=float)
        if self.delta is None:
            self.delta = rate.copy()
            self._rate = rate.copy()
            return self.estimate
        exponent = g.p1 / g.q1
        model = self.inverse_inertia @ (previous_torque - cross(self._rate, self.inertia @ self._rate))
        self.delta = self.delta + dt * (
            model - g.alpha1 * self._error - g.beta1 * sig_power(self._error, exponent) + self.s1
        )
        error = self.delta - rate
        error_rate = (error - self._error) / dt
        self.surface = g.alpha1 * error + error_rate + g.beta1 * sig_power(error, exponent)
        self.s1 = self.s1 + dt * (-g.m * self.surface - g.n * np.sign(self.surface))
        self._error = error
        self._rate = rate
        finite = np.isfinite(self.delta).all() and np.isfinite(self.s1).all() and np.isfinite(error).all()
        if not (finite and np.isfinite(self.estimate).all()):
            self.restart(rate)
        return self.estimate

    def restart(self, rate: np.ndarray) -> None:
        """Start again at this measurement, as at the first step (``D_hat = 0``); counted."""
        self.reset()
        self.delta = rate.copy()
        self._rate = rate.copy()
        self.resets += 1
