"""Elementwise switching functions used by the sliding-mode laws (SPEC notation)."""

from __future__ import annotations

import numpy as np


def sig_power(x: np.ndarray, exponent: float) -> np.ndarray:
    """``sig^a(x) = |x|^a sign(x)``, per element (SPEC notation)."""
    return np.abs(x) ** exponent * np.sign(x)


def saturation(x: np.ndarray, boundary_layer: float) -> np.ndarray:
    """``sat(x) = clip(x / Phi, -1, 1)``: the boundary-layer replacement of ``sign`` in (53)."""
    return np.clip(x / boundary_layer, -1.0, 1.0)
