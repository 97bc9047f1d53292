"""Apparent mass and inertia of a ram-air canopy, Lissaman & Brown (1993) (ANCHORS "9-DOF model").

Canopy thickness ``t``, chord ``c``, span ``b``, arc height ``a``; ``abar = a/b``, ``tbar = t/c``,
``AR = b/c``. Axes: A along the chord (x), B spanwise (y), C normal (z); IA roll, IB pitch, IC yaw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ApparentMass:
    """Diagonal apparent mass (kg) and apparent inertia (kg m^2) in canopy axes."""

    mass_kg: tuple[float, float, float]
    inertia_kg_m2: tuple[float, float, float]


def lissaman_brown(
    air_density: float, span: float, chord: float, thickness: float, arc_height: float
) -> ApparentMass:
    """Lissaman-Brown apparent mass and inertia (before rotation by the rigging angle)."""
    rho, b, c, t = air_density, span, chord, thickness
    abar, tbar, ar = arc_height / span, thickness / chord, span / chord
    ratio = ar / (1.0 + ar)
    a_mass = 0.666 * rho * (1.0 + 8.0 / 3.0 * abar**2) * t**2 * b
    b_mass = 0.267 * rho * (1.0 + 2.0 * (abar**2 / tbar**2) * ar**2 * (1.0 - tbar**2)) * t**2 * c
    c_mass = 0.785 * rho * math.sqrt(1.0 + 2.0 * abar**2 * (1.0 - tbar**2)) * ratio * c**2 * b
    ia = 0.055 * rho * ratio * c**2 * b**3
    ib = 0.0308 * rho * ratio * (1.0 + (math.pi / 6.0) * (1.0 + ar) * ar * abar**2 * tbar**2) * c**4 * b
    ic = 0.0555 * rho * (1.0 + 8.0 * abar**2) * t**2 * b**3
    return ApparentMass((a_mass, b_mass, c_mass), (ia, ib, ic))
