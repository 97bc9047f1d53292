"""Parameter sets of the parafoil-substage combination, as data (``hil/params/*.toml``).

Frames: each body has its own axes, x forward, y right, z down (NED-like body axes). Vectors from the
joint (confluence point C) to each body's centre of mass are given in that body's axes: the canopy
sits above the joint (negative z), the substage below it (positive z). See ``docs/parameters-*.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
from annotated_types import Ge, Gt, Len
from pydantic import ConfigDict

from hil.core.actuation import BrakeChain
from hil.core.parafoil.apparent_mass import lissaman_brown

_STRICT = ConfigDict(extra="forbid", strict=True)
Vector3 = Annotated[list[float], Len(3, 3)]
Positive = Annotated[float, Gt(0)]


@dataclass(frozen=True)
class Environment:
    __pydantic_config__ = _STRICT
    air_density_kg_m3: Positive = 1.225
    gravity_m_s2: Positive = 9.80665


@dataclass(frozen=True)
class CanopyAerodynamics:
    """Single-point coefficients (ANCHORS "Aerodynamics, single point"); per rad, per unit brake."""

    __pydantic_config__ = _STRICT
    CL0: float = 0.0
    CLa: float = 0.0
    CLds: float = 0.0
    CD0: float = 0.0
    CDa2: float = 0.0
    CDds: float = 0.0
    CYb: float = 0.0
    Clb: float = 0.0
    Clp: float = 0.0
    Clr: float = 0.0
    Clda: float = 0.0
    Cm0: float = 0.0
    Cma: float = 0.0
    Cmq: float = 0.0
    Cnb: float = 0.0
    Cnp: float = 0.0
    Cnr: float = 0.0
    Cnda: float = 0.0


@dataclass(frozen=True)
class Canopy:
    __pydantic_config__ = _STRICT
    area_m2: Positive
    span_m: Positive
    chord_m: Positive
    thickness_m: Positive
    arc_height_m: Annotated[float, Ge(0)]
    mass_kg: Positive  # structural mass (canopy, lines): what gravity acts on
    inertia_kg_m2: Vector3  # about the canopy centre of mass, canopy axes (diagonal)
    joint_to_cg_m: Vector3  # from the confluence point to the canopy centre of mass, canopy axes
    # Air enclosed in the cells moves with the canopy: it adds to the inertial mass, not the weight
    # (buoyancy cancels it). Already included in inertia_kg_m2.
    enclosed_air_kg: Annotated[float, Ge(0)] = 0.0
    rigging_angle_deg: float = 0.0  # incidence of the canopy axes relative to the body axes
    aerodynamics: CanopyAerodynamics = CanopyAerodynamics()
    # "lissaman_brown" computes the apparent mass from the geometry; "given" uses the two lists below.
    apparent_mass_model: Literal["lissaman_brown", "given", "none"] = "lissaman_brown"
    apparent_mass_kg: Vector3 | None = None
    apparent_inertia_kg_m2: Vector3 | None = None
    # Multi-panel aerodynamics (0 = single point): panels spread along the arc.
    panels: Annotated[int, Ge(0)] = 0


@dataclass(frozen=True)
class Payload:
    __pydantic_config__ = _STRICT
    mass_kg: Positive
    inertia_kg_m2: Vector3
    joint_to_cg_m: Vector3
    drag_area_m2: Annotated[float, Ge(0)]
    drag_coefficient: Annotated[float, Ge(0)]


@dataclass(frozen=True)
class Joint:
    """Torsional joint about the yaw axis: ``M_C = Kc (psi_p - psi_b) + Cc (dpsi_p - dpsi_b)``."""

    __pydantic_config__ = _STRICT
    stiffness_N_m_rad: Annotated[float, Ge(0)] = 30.0
    damping_N_m_s_rad: Annotated[float, Ge(0)] = 10.0


@dataclass(frozen=True)
class ParameterSetInfo:
    __pydantic_config__ = _STRICT
    name: str
    description: str
    source: str = ""


@dataclass(frozen=True)
class ParameterSet:
    __pydantic_config__ = _STRICT
    parameter_set: ParameterSetInfo
    canopy: Canopy
    payload: Payload
    environment: Environment = Environment()
    joint: Joint = Joint()
    # The brake chain (servo -> line -> deflection) and its limits; None: the set has none.
    brakes: BrakeChain | None = None

    def apparent(self) -> tuple[np.ndarray, np.ndarray]:
        """Apparent mass and inertia (diagonals, canopy axes) per the chosen model."""
        c = self.canopy
        if c.apparent_mass_model == "none":
            return np.zeros(3), np.zeros(3)
        if c.apparent_mass_model == "given":
            if c.apparent_mass_kg is None or c.apparent_inertia_kg_m2 is None:
                raise ValueError(
                    "apparent_mass_model 'given' needs apparent_mass_kg and apparent_inertia_kg_m2"
                )
            return np.array(c.apparent_mass_kg), np.array(c.apparent_inertia_kg_m2)
        am = lissaman_brown(
            self.environment.air_density_kg_m3, c.span_m, c.chord_m, c.thickness_m, c.arc_height_m
        )
        return np.array(am.mass_kg), np.array(am.inertia_kg_m2)

    def effective_parafoil_inertia(self) -> np.ndarray:
        """The controller's ``Ip`` by default: canopy inertia plus apparent inertia (3x3, diagonal)."""
        return np.diag(np.array(self.canopy.inertia_kg_m2) + self.apparent()[1])
