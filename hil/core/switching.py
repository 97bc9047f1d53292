"""Elementwise switching functions used by the sliding-mode laws (SPEC notation)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def sig_power(x: NDArray[np.float64], exponent: float) -> NDArray[np.float64]:
    """``sig^a(x) = |x|^a sign(x)``, per element (SPEC notation)."""
    return np.abs(x) ** exponent * np.sign(x)


def saturation(x: NDArray[np.float64], boundary_layer: float) -> NDArray[np.float64]:
    """``sat(x) = clip(x / Phi, -1, 1)``: the boundary-layer replacement of ``sign`` in (53)."""
    return np.clip(x / boundary_layer, -1.0, 1.0)
