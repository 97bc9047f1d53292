"""The 9-DOF parafoil-substage plant (paper (1)), with the step interface of the second-order one.

The right-hand side and RK4 live in :mod:`hil.core.plants.nine_dof_kernel`, compiled by numba: a 12x12
solve per derivative in plain numpy costs about 30 us of call overhead alone, four times per step,
while the real-time plant has 1 ms per step on a machine it shares (``bench/bench_nine_dof.py``).

:class:`NineDofModel` packs a :class:`~hil.core.parafoil.params.ParameterSet` and :class:`NineDofOptions`
into the kernel's records once (``MODEL``, ``PANEL``); :class:`NineDofPlant` holds the state and
steps it. :func:`find_trim` settles the model into its steady glide (or steady turn) by simulation,
and :func:`glide_quantities` reads the trim quantities out of a state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Annotated

import numpy as np
from annotated_types import Ge, Interval, Len
from pydantic import ConfigDict

from hil.core.parafoil.params import ParameterSet
from hil.core.plants import nine_dof_kernel as kernel
from hil.core.plants.base import Measurement
from hil.core.plants.nine_dof_kernel import ATTITUDE_B, ATTITUDE_P, POSITION, RATE_B, RATE_P, VELOCITY, part

_STRICT = ConfigDict(extra="forbid", strict=True)
Vector3 = Annotated[list[float], Len(3, 3)]
Brake = Annotated[float, Interval(ge=0.0, le=1.0)]


@dataclass(frozen=True)
class Gust:
    """A 1-cosine gust added to the constant wind: ``A (1 - cos(2 pi (t - t0)/T)) / 2`` on [t0, t0+T]."""

    __pydantic_config__ = _STRICT
    amplitude_m_s: Vector3 = field(default_factory=lambda: [0.0, 0.0, 0.0])
    start_s: Annotated[float, Ge(0)] = 0.0
    duration_s: Annotated[float, Ge(0)] = 0.0  # 0 = no gust


@dataclass(frozen=True)
class NineDofOptions:
    """What a scenario may change about the 9-DOF model without editing the parameter set."""

    __pydantic_config__ = _STRICT
    aerodynamics: bool = True
    wind_m_s: Vector3 = field(default_factory=lambda: [0.0, 0.0, 0.0])  # inertial NED
    gust: Gust = Gust()
    brakes: Annotated[list[Brake], Len(2, 2)] = field(default_factory=lambda: [0.0, 0.0])  # left, right
    panels: Annotated[int, Ge(0)] | None = None  # None = the parameter set's choice
    joint_stiffness_N_m_rad: Annotated[float, Ge(0)] | None = None
    joint_damping_N_m_s_rad: Annotated[float, Ge(0)] | None = None


def _rotation_y(angle: float) -> np.ndarray:
    """Frame rotation about y (parent components to child components)."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def _rotation_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])


def panel_geometry(
    span: float, arc_height: float, n_panels: int, rigging: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Panel centres (p axes, relative to the canopy CG), axes and brake weights on a circular arc.

    The arc has chord ``span`` and height ``arc_height``; panels are equal in angle. A panel's
    axes are the canopy axes (rigging) turned about x by minus its arc angle, so that its lift
    leans inboard. Brakes act on the outer half of each side, ramping from 0 at the quarter span
    to 1 at the tip.
    """
    rig = _rotation_y(rigging)
    positions = np.zeros((n_panels, 3))
    rotations = np.zeros((n_panels, 3, 3))
    brakes = np.zeros((n_panels, 2))
    if arc_height > 0:
        radius = (arc_height**2 + (span / 2.0) ** 2) / (2.0 * arc_height)
        half_angle = math.asin(min(1.0, span / 2.0 / radius))
    else:
        radius, half_angle = math.inf, 0.0
    angles = -half_angle + (np.arange(n_panels) + 0.5) * (2.0 * half_angle / n_panels)
    for i, angle in enumerate(angles):
        if math.isinf(radius):
            y, z = -span / 2.0 + (i + 0.5) * span / n_panels, 0.0
        else:
            y, z = radius * math.sin(angle), radius * (1.0 - math.cos(angle))
        positions[i] = (0.0, y, z)
        rotations[i] = _rotation_x(-angle) @ rig
        reach = abs(y) / (span / 2.0)
        weight = max(0.0, min(1.0, (reach - 0.5) / 0.5))
        brakes[i, 0 if y < 0 else 1] = weight
    positions[:, 2] -= positions[:, 2].mean()
    positions = positions @ rig  # canopy axes to p axes: rig^T v, row-wise
    return positions, rotations, brakes


class NineDofModel:
    """A parameter set and options packed into the kernel's records (built once): ``record``, the
    0-d MODEL array (its ``parameters`` and ``coefficients`` as 0-d views), and ``panels``, the
    PANEL rows (none for single-point aerodynamics). ``inertia_b``, ``inertia_p``,
    ``apparent_mass``, ``r_b`` and ``r_p`` are views of the record's mass properties."""

    def __init__(self, params: ParameterSet, options: NineDofOptions | None = None) -> None:
        self.params = params
        self.options = options = options or NineDofOptions()
        canopy, payload, env = params.canopy, params.payload, params.environment
        rigging = math.radians(canopy.rigging_angle_deg)
        rig = _rotation_y(rigging)
        apparent_mass, apparent_inertia = params.apparent()
        record = self.record = np.zeros((), kernel.MODEL)
        record["apparent_mass"] = rig.T @ np.diag(apparent_mass) @ rig  # I_F in p axes
        record["inertia_parafoil"] = np.diag(canopy.inertia_kg_m2) + rig.T @ np.diag(apparent_inertia) @ rig
        record["inertia_substage"] = np.diag(payload.inertia_kg_m2)
        record["joint_to_parafoil_cg"] = canopy.joint_to_cg_m
        record["joint_to_substage_cg"] = payload.joint_to_cg_m
        self.apparent_mass = record["apparent_mass"]
        self.inertia_p = record["inertia_parafoil"]
        self.inertia_b = record["inertia_substage"]
        self.r_p = record["joint_to_parafoil_cg"]
        self.r_b = record["joint_to_substage_cg"]
        n_panels = canopy.panels if options.panels is None else options.panels
        self.panels = np.zeros(n_panels, kernel.PANEL)
        if n_panels:
            self.panels["position"], self.panels["axes"], self.panels["brake_weights"] = panel_geometry(
                canopy.span_m, canopy.arc_height_m, n_panels, rigging
            )
        p = self.parameters = record["parameters"]
        p["mass_substage"] = payload.mass_kg
        p["mass_parafoil"] = canopy.mass_kg + canopy.enclosed_air_kg
        p["mass_parafoil_structure"] = canopy.mass_kg
        p["gravity"] = env.gravity_m_s2
        p["air_density"] = env.air_density_kg_m3
        p["area"] = canopy.area_m2
        p["span"] = canopy.span_m
        p["chord"] = canopy.chord_m
        p["rigging_cos"] = math.cos(rigging)
        p["rigging_sin"] = math.sin(rigging)
        p["payload_drag"] = payload.drag_area_m2 * payload.drag_coefficient
        joint = params.joint
        p["joint_stiffness"] = (
            joint.stiffness_N_m_rad
            if options.joint_stiffness_N_m_rad is None
            else options.joint_stiffness_N_m_rad
        )
        p["joint_damping"] = (
            joint.damping_N_m_s_rad
            if options.joint_damping_N_m_s_rad is None
            else options.joint_damping_N_m_s_rad
        )
        p["wind"] = options.wind_m_s
        p["gust"] = options.gust.amplitude_m_s
        p["gust_start"] = options.gust.start_s
        p["gust_duration"] = options.gust.duration_s
        p["aerodynamics_on"] = options.aerodynamics
        p["panels"] = n_panels
        aero = canopy.aerodynamics
        self.coefficients = record["coefficients"]
        for name in kernel.COEFFICIENT_NAMES:
            self.coefficients[name] = getattr(aero, name)
        self.brakes = np.array(options.brakes, dtype=float)

    @property
    def total_weight_mass(self) -> float:
        return self.params.payload.mass_kg + self.params.canopy.mass_kg

    def _arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """The kernel's model arguments after ``t, x, (dt,) tau, brakes``: the 0-d MODEL array and
        the PANEL rows."""
        return self.record, self.panels

    def derivative(
        self, t: float, x: np.ndarray, torque: np.ndarray, brakes: np.ndarray | None = None
    ) -> np.ndarray:
        b = self.brakes if brakes is None else np.asarray(brakes, float)
        dx: np.ndarray = kernel.derivative(t, x, np.asarray(torque, float), b, *self._arrays())
        return dx

    def accelerations(
        self, t: float, x: np.ndarray, torque: np.ndarray, brakes: np.ndarray | None = None
    ) -> tuple[np.ndarray, float]:
        """``(z, M_C)``: the solved ``[dw_b, dw_p, a_C, F_C]`` and the joint moment."""
        b = self.brakes if brakes is None else np.asarray(brakes, float)
        z_mc: tuple[np.ndarray, float] = kernel.solve_accelerations(
            t, x, np.asarray(torque, float), b, *self._arrays()
        )
        return z_mc

    def step(
        self, t: float, x: np.ndarray, torque: np.ndarray, dt: float, brakes: np.ndarray | None = None
    ) -> np.ndarray:
        b = self.brakes if brakes is None else np.asarray(brakes, float)
        stepped: np.ndarray = kernel.rk4_step(t, x, dt, np.asarray(torque, float), b, *self._arrays())
        return stepped

    def run(
        self,
        t: float,
        x: np.ndarray,
        dt: float,
        steps: int,
        torque: np.ndarray | None = None,
        brakes: np.ndarray | None = None,
    ) -> np.ndarray:
        tq = np.zeros(3) if torque is None else np.asarray(torque, float)
        b = self.brakes if brakes is None else np.asarray(brakes, float)
        final: np.ndarray = kernel.run_steps(t, x, dt, steps, tq, b, *self._arrays())
        return final

    def analytic_guess(self) -> np.ndarray:
        """A starting state near the steady glide: level attitude, velocity along an L/D of 4."""
        p = self.params
        gamma = math.atan(0.25)
        aero = p.canopy.aerodynamics
        cl = max(0.2, aero.CL0 + aero.CLa * 0.1)
        speed = math.sqrt(
            2.0
            * self.total_weight_mass
            * p.environment.gravity_m_s2
            / (p.environment.air_density_kg_m3 * p.canopy.area_m2 * cl)
        )
        x = np.zeros(kernel.N_STATE)
        x[VELOCITY] = speed * math.cos(gamma)  # north
        x[VELOCITY + 2] = speed * math.sin(gamma)  # down
        return x


def euler_rate_vector(attitude: np.ndarray, rate: np.ndarray) -> np.ndarray:
    return np.array(kernel.euler_rates(attitude[0], attitude[1], rate[0], rate[1], rate[2]))


def find_trim(model: NineDofModel, settle_s: float = 300.0, dt: float = 0.01) -> np.ndarray:
    """Settle into steady flight by simulation (the model's own damping), position reset to zero.

    Gusts are ignored here (the search runs with the gust switched off).
    """
    if model.options.gust.duration_s > 0:
        model = NineDofModel(model.params, replace(model.options, gust=Gust()))
    x = model.run(0.0, model.analytic_guess(), dt, int(round(settle_s / dt)))
    x = x.copy()
    part(x, POSITION)[:] = 0.0
    return x


def glide_quantities(model: NineDofModel, x: np.ndarray) -> dict[str, float]:
    """Trim quantities of a state, and the analytic steady-glide prediction from its own CL and CD.

    Analytic (ANCHORS checks): ``tan(gamma) = CD_total / CL``, ``V = sqrt(2 m g cos(gamma)/(rho S CL))``,
    ``V_z = V sin(gamma)``, with ``CD_total = CD + S_b CD_b / S`` and ``m`` the weight mass.
    """
    p = model.params
    rho, area = p.environment.air_density_kg_m3, p.canopy.area_m2
    attitude_p, attitude_b = part(x, ATTITUDE_P), part(x, ATTITUDE_B)
    velocity, rate_p, rate_b = part(x, VELOCITY), part(x, RATE_P), part(x, RATE_B)
    wind = model.parameters["wind"]
    rel = velocity - wind
    speed = float(np.linalg.norm(rel))
    sink = float(velocity[2])
    horizontal = float(math.hypot(velocity[0], velocity[1]))
    rigging = math.radians(p.canopy.rigging_angle_deg)
    tp = kernel.direction_cosines(attitude_p[0], attitude_p[1], attitude_p[2])
    va = tp @ rel + np.cross(rate_p, model.r_p)
    vc = _rotation_y(rigging) @ va
    alpha = math.atan2(vc[2], vc[0])
    aero = p.canopy.aerodynamics
    brakes = model.brakes
    d_sym = min(brakes)
    cl = aero.CL0 + aero.CLa * alpha + aero.CLds * d_sym
    cd = aero.CD0 + aero.CDa2 * alpha**2 + aero.CDds * d_sym
    cd_total = cd + p.payload.drag_area_m2 * p.payload.drag_coefficient / area
    gamma_pred = math.atan2(cd_total, cl) if cl > 0 else math.nan
    weight = model.total_weight_mass * p.environment.gravity_m_s2
    speed_pred = math.sqrt(2.0 * weight * math.cos(gamma_pred) / (rho * area * cl)) if cl > 0 else math.nan
    rates_p = euler_rate_vector(attitude_p, rate_p)
    rates_b = euler_rate_vector(attitude_b, rate_b)
    return {
        "airspeed_m_s": speed,
        "sink_rate_m_s": sink,
        "horizontal_speed_m_s": horizontal,
        "glide_ratio": horizontal / sink if sink > 0 else math.inf,
        "glide_angle_deg": math.degrees(math.atan2(sink, horizontal)),
        "alpha_canopy_deg": math.degrees(alpha),
        "pitch_parafoil_deg": math.degrees(attitude_p[1]),
        "pitch_substage_deg": math.degrees(attitude_b[1]),
        "roll_parafoil_deg": math.degrees(attitude_p[0]),
        "roll_substage_deg": math.degrees(attitude_b[0]),
        "relative_yaw_deg": math.degrees(attitude_p[2] - attitude_b[2]),
        "turn_rate_deg_s": math.degrees(rates_b[2]),
        "turn_rate_parafoil_deg_s": math.degrees(rates_p[2]),
        "CL": cl,
        "CD_total": cd_total,
        "analytic_glide_ratio": cl / cd_total if cd_total > 0 else math.inf,
        "analytic_airspeed_m_s": speed_pred,
        "analytic_sink_rate_m_s": speed_pred * math.sin(gamma_pred),
    }


class NineDofPlant:
    """The 9-DOF model as a plant block: state, one RK4 step with the torque held, measurement.

    The measurement is the parafoil's Euler attitude and its time derivative (what the controller's
    second-order model (3) calls ``Theta_p`` and ``w_p``). The torque acts on the parafoil in body
    axes. The plant starts from ``initial_state`` (default: the trim of its options), with the
    parafoil and substage yaw offset by ``initial_attitude[2]``.
    """

    def __init__(
        self,
        model: NineDofModel,
        initial_state: np.ndarray | None = None,
        initial_attitude: np.ndarray | None = None,
    ) -> None:
        self.model = model
        if initial_state is None:
            initial_state = find_trim(model)
        x0 = np.array(initial_state, dtype=float)
        if initial_attitude is not None:
            offset = np.asarray(initial_attitude, float)
            # roll and pitch of trim are kept; a yaw offset turns the whole system
            x0[ATTITUDE_P + 2] += offset[2]
            x0[ATTITUDE_B + 2] += offset[2]
            c, s = math.cos(offset[2]), math.sin(offset[2])
            velocity = part(x0, VELOCITY)
            vx, vy = velocity[0], velocity[1]
            velocity[0], velocity[1] = c * vx - s * vy, s * vx + c * vy
        self._initial = x0
        self.state = x0.copy()
        self.time = 0.0
        self._tau = np.zeros(3)
        self.brakes = model.brakes.copy()
        self._brake_torque = np.zeros(3)
        self._workspace = kernel.rk4_workspace()  # advance_checked's scratch

    def reset(self) -> None:
        self.state = self._initial.copy()
        self.time = 0.0
        self.brakes = self.model.brakes.copy()
        self._brake_torque[:] = 0.0

    def actuate(self, brakes: np.ndarray, brake_torque: np.ndarray) -> None:
        """Brake actuation (:mod:`hil.core.actuation`): hold these deflections (left, right) from the
        next step on; ``brake_torque``, the part of the received torque the brakes make through the
        aerodynamics, is no longer applied as a torque."""
        self.brakes = np.array(brakes, dtype=float)
        self._brake_torque[:] = brake_torque

    def step(self, torque: np.ndarray, dt: float) -> None:
        self._tau[:] = torque
        self._tau -= self._brake_torque
        self.state = self.model.step(self.time, self.state, self._tau, dt, self.brakes)
        self.time += dt

    def measurement(self) -> Measurement:
        attitude = part(self.state, ATTITUDE_P)
        return Measurement(attitude.copy(), euler_rate_vector(attitude, part(self.state, RATE_P)))

    def report(self, out: np.ndarray) -> None:
        """The plant's rows of the STATE layout into ``out`` rows 0-5 (:data:`~hil.core.plants.base.REPORT`):
        the measurement, the parafoil's body rates, the substage's attitude, position and velocity."""
        kernel.report_into(self.state, out)

    def advance_checked(self, torque: np.ndarray, tau_d: np.ndarray, dt: float, limits: np.ndarray) -> int:
        """``step(torque + tau_d, dt)`` and the envelope check of the new state in one compiled call
        (the state is stepped in place, without a heap allocation): the code of
        :func:`hil.core.plausibility.state_code` of both bodies' attitudes and rates and the velocity
        against ``limits`` (attitude, rate, speed). Float64 arrays of 3 only."""
        m3, a, v = self._workspace
        record, panels = self.model._arrays()
        code: int = kernel.advance_checked(
            self.time, self.state, dt, torque, tau_d, self._brake_torque, self.brakes,
            record, panels, self._tau, m3, a, v, limits,
        )  # fmt: skip
        self.time += dt
        return code
