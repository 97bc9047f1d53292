"""Uncertain disturbance torque ``tau_d``: band-limited white noise with a seed (SPEC 8, E4).

As Simulink's band-limited white noise block: a new independent normal sample every
``sample_time_s``, held in between, with standard deviation ``std_Nm`` (noise power
``std^2 * sample_time``). Seeded, so a run repeats exactly.
"""

from __future__ import annotations

import numpy as np


class WhiteNoiseTorque:
    """Held normal samples on the masked axes; ``sample(t)`` must move forward in time."""

    def __init__(self, std_Nm: float, sample_time_s: float, seed: int, axes_mask) -> None:
        if std_Nm < 0 or sample_time_s <= 0:
            raise ValueError("white noise needs std >= 0 and sample time > 0")
        self.std = std_Nm
        self.sample_time = sample_time_s
        self.seed = seed
        self.mask = np.asarray(axes_mask, dtype=float)
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._index = -1
        self._value = np.zeros(3)

    def sample(self, t: float) -> np.ndarray:
        index = int(np.floor(t / self.sample_time + 1e-9))
        while self._index < index:
            self._value = self.std * self._rng.standard_normal(3) * self.mask
            self._index += 1
        return self._value


class NoDisturbance:
    """``tau_d = 0``."""

    def reset(self) -> None:
        pass

    def sample(self, t: float) -> np.ndarray:
        return np.zeros(3)
