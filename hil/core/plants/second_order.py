"""Simplified second-order attitude model of the parafoil, paper (3)/(8), SPEC section 1.

``dTheta/dt = w``, ``dw/dt = Ip^-1 (-w x (Ip w) + torque)``, stepped by classical RK4 with the
torque held over the step (zero-order hold). The step is compiled and allocation-free: the plant
server calls it once per real-time step, and the batch simulator (:mod:`hil.sim.batch`) once per
member and step, the very same function.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

from hil.core.plants.base import Measurement
from hil.core.plausibility import state_code

NO_VELOCITY = np.zeros(3)
"""The second-order model has no velocity: the envelope check's speed is that of zeros (as
:func:`hil.core.plausibility.state_violation` without one)."""


@njit(cache=True, inline="always")
def _rhs(
    x: NDArray[np.float64],
    torque: NDArray[np.float64],
    inertia: NDArray[np.float64],
    inverse: NDArray[np.float64],
    k: NDArray[np.float64],
    row: int,
) -> None:
    """Right-hand side of (3) at ``x = [Theta, w]`` into ``k[row]``."""
    r0, r1, r2 = x[3], x[4], x[5]
    ip0 = inertia[0, 0] * r0 + inertia[0, 1] * r1 + inertia[0, 2] * r2
    ip1 = inertia[1, 0] * r0 + inertia[1, 1] * r1 + inertia[1, 2] * r2
    ip2 = inertia[2, 0] * r0 + inertia[2, 1] * r1 + inertia[2, 2] * r2
    t0 = torque[0] - (r1 * ip2 - r2 * ip1)
    t1 = torque[1] - (r2 * ip0 - r0 * ip2)
    t2 = torque[2] - (r0 * ip1 - r1 * ip0)
    k[row, 0], k[row, 1], k[row, 2] = r0, r1, r2
    for i in range(3):
        k[row, 3 + i] = inverse[i, 0] * t0 + inverse[i, 1] * t1 + inverse[i, 2] * t2


@njit(cache=True)
def rk4_step(
    x: NDArray[np.float64],
    torque: NDArray[np.float64],
    dt: float,
    inertia: NDArray[np.float64],
    inverse: NDArray[np.float64],
    k: NDArray[np.float64],
    xs: NDArray[np.float64],
) -> None:
    """One classical RK4 step of (3) in place on ``x`` (6); ``k`` (4, 6) and ``xs`` (6) are scratch."""
    half = 0.5 * dt
    _rhs(x, torque, inertia, inverse, k, 0)
    for i in range(6):
        xs[i] = x[i] + half * k[0, i]
    _rhs(xs, torque, inertia, inverse, k, 1)
    for i in range(6):
        xs[i] = x[i] + half * k[1, i]
    _rhs(xs, torque, inertia, inverse, k, 2)
    for i in range(6):
        xs[i] = x[i] + dt * k[2, i]
    _rhs(xs, torque, inertia, inverse, k, 3)
    sixth = dt / 6.0
    for i in range(6):
        x[i] = x[i] + sixth * (k[0, i] + 2.0 * k[1, i] + 2.0 * k[2, i] + k[3, i])


@njit(cache=True)
def report_into(x: NDArray[np.float64], out: NDArray[np.float64]) -> None:
    """The plant's rows of the STATE layout (:data:`hil.core.plants.base.REPORT`) of ``x`` into
    ``out`` rows 0-5: attitude, its rate, the body rate (the same as the rate in (3)), and zeros for
    the substage's attitude, the position and the velocity, which this model does not have."""
    for j in range(3):
        out[0, j] = x[j]
        out[1, j] = x[3 + j]
        out[2, j] = x[3 + j]
        out[3, j] = 0.0
        out[4, j] = 0.0
        out[5, j] = 0.0


@njit(cache=True)
def advance_checked(
    x: NDArray[np.float64],
    torque: NDArray[np.float64],
    tau_d: NDArray[np.float64],
    dt: float,
    inertia: NDArray[np.float64],
    inverse: NDArray[np.float64],
    k: NDArray[np.float64],
    xs: NDArray[np.float64],
    tau: NDArray[np.float64],
    limits: NDArray[np.float64],
) -> int:
    """:func:`rk4_step` in place on ``x`` under ``torque + tau_d`` (the arithmetic of
    ``SecondOrderPlant.step(torque + tau_d, dt)``), then the envelope check of the new state
    (:func:`hil.core.plausibility.state_code` against ``limits``: attitude, rate, speed). ``tau``
    (3) is scratch."""
    for i in range(3):
        tau[i] = torque[i] + tau_d[i]
    rk4_step(x, tau, dt, inertia, inverse, k, xs)
    return state_code(x[:3], x[3:6], NO_VELOCITY, limits[0], limits[1], limits[2])


class SecondOrderPlant:
    """The model (3) as a plant block. ``torque`` is everything acting on the parafoil: delivered
    actuator torque ``tau_c`` plus the disturbance ``tau_d``. State ``[Theta (3), w (3)]``."""

    def __init__(
        self,
        inertia: np.ndarray,
        initial_attitude: np.ndarray | None = None,
        initial_rate: np.ndarray | None = None,
    ) -> None:
        self.inertia = np.ascontiguousarray(inertia, dtype=float)
        self.inverse_inertia = np.linalg.inv(self.inertia)
        zeros = np.zeros(3)
        self._initial = np.concatenate(
            [
                zeros if initial_attitude is None else np.asarray(initial_attitude, float),
                zeros if initial_rate is None else np.asarray(initial_rate, float),
            ]
        )
        self.state = self._initial.copy()
        self._k = np.empty((4, 6))
        self._xs = np.empty(6)
        self._tau = np.empty(3)

    def reset(self) -> None:
        self.state = self._initial.copy()

    def derivative(self, state: np.ndarray, torque: np.ndarray) -> np.ndarray:
        """Right-hand side of (3)."""
        k = np.empty((1, 6))
        _rhs(np.asarray(state, float), np.asarray(torque, float), self.inertia, self.inverse_inertia, k, 0)
        rhs: np.ndarray = k[0]
        return rhs

    def step(self, torque: np.ndarray, dt: float) -> None:
        state = self.state.copy()
        rk4_step(
            state, np.asarray(torque, float), float(dt), self.inertia, self.inverse_inertia, self._k, self._xs
        )
        self.state = state

    def measurement(self) -> Measurement:
        return Measurement(self.state[:3].copy(), self.state[3:].copy())

    def report(self, out: np.ndarray) -> None:
        """The plant's rows of the STATE layout into ``out`` rows 0-5 (:data:`.base.REPORT`)."""
        report_into(self.state, out)

    def advance_checked(self, torque: np.ndarray, tau_d: np.ndarray, dt: float, limits: np.ndarray) -> int:
        """``step(torque + tau_d, dt)`` and the envelope check of the new state in one compiled call
        (the state is stepped in place): :func:`hil.core.plausibility.state_code` against ``limits``
        (attitude, rate, speed). Float64 arrays of 3 only."""
        code: int = advance_checked(
            self.state,
            torque,
            tau_d,
            dt,
            self.inertia,
            self.inverse_inertia,
            self._k,
            self._xs,
            self._tau,
            limits,
        )
        return code
