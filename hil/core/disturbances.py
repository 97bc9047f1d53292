"""Uncertain disturbance torque ``tau_d``: band-limited white noise with a seed (SPEC 8, E4).

As Simulink's band-limited white noise block: a new independent normal sample every
``sample_time_s``, held in between, with standard deviation ``std_Nm`` (noise power
``std^2 * sample_time``). Seeded, so a run repeats exactly.

The noise is open-loop: ``sample(t)`` gives one step's torque (the scalar loop, the plant server),
``samples(times)`` a chunk of steps at once (the batch simulator), from the same draws.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

AHEAD = 1024
"""Rows of noise drawn at a time (one per sample interval): a draw per step costs more than the step's
share of a block."""


class WhiteNoiseTorque:
    """Held normal samples on the masked axes; ``sample(t)`` must move forward in time."""

    def __init__(self, std_Nm: float, sample_time_s: float, seed: int, axes_mask: ArrayLike) -> None:
        if std_Nm < 0 or sample_time_s <= 0:
            raise ValueError("white noise needs std >= 0 and sample time > 0")
        self.std = std_Nm
        self.sample_time = sample_time_s
        self.seed = seed
        self.mask: NDArray[np.float64] = np.asarray(axes_mask, dtype=float)
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._index = -1  # the sample interval of the value held
        self._value = np.zeros(3)
        self._ahead = np.zeros((0, 3))  # draws made ahead of time, not used yet (in order)
        self._next = 0  # the first of them not used

    def _draw(self, count: int) -> np.ndarray:
        """The next ``count`` samples, one row each: the generator's stream drawn a block of
        :data:`AHEAD` rows at a time (the same numbers, in the same order, as one draw per row)."""
        if self._next + count > len(self._ahead):
            rest = self._ahead[self._next :]
            fresh = self.std * self._rng.standard_normal((max(AHEAD, count), 3)) * self.mask
            self._ahead, self._next = np.concatenate([rest, fresh]), 0
        rows = self._ahead[self._next : self._next + count]
        self._next += count
        return rows

    def sample(self, t: float) -> np.ndarray:
        index = math.floor(t / self.sample_time + 1e-9)
        if index > self._index:
            self._value = self._draw(index - self._index)[-1]
            self._index = index
        return self._value

    def samples(self, times: np.ndarray) -> np.ndarray:
        """``sample(t)`` for each of ``times`` (rising), one row each."""
        index = np.floor(np.asarray(times, dtype=float) / self.sample_time + 1e-9).astype(np.int64)
        fresh = max(0, int(index[-1]) - self._index)
        table = np.concatenate([self._value[None, :], self._draw(fresh)])
        rows = table[index - self._index]
        self._index += fresh
        self._value = table[-1]
        return rows


class NoDisturbance:
    """``tau_d = 0``."""

    def reset(self) -> None:
        pass

    def sample(self, t: float) -> np.ndarray:
        return np.zeros(3)

    def samples(self, times: np.ndarray) -> np.ndarray:
        return np.zeros((len(times), 3))
