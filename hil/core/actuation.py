"""Actuation a parafoil can deliver: the brake chain, its limits, and the allocation of a torque.

The paper's laws command a three-axis torque ``tau`` on the parafoil (paper (1), (3)). A parafoil
has two inputs, the left and right trailing-edge deflections ``dL, dR`` in ``[0, 1]`` (the 9-DOF
model's brakes, :func:`hil.core.plants.nine_dof_kernel.canopy_loads`), pulled down by a winch (heavy
set) or servos (scaled set) through the brake lines. Three actuations (``[actuator] kind`` of a
scenario):

``ideal``
    the paper's abstraction: the command reaches the plant as a torque, unlimited.
``limited``
    the command still reaches the plant as a torque, but clipped to a torque limit and slewed at
    a torque rate limit (by default the brake chain's own envelope at trim, :func:`brake_envelope`:
    one brake's full moment, reversed at the rate of both brakes moving in opposite senses).
``brakes``
    the command is allocated to brake deflections (:func:`allocate_brakes`), the brake chain moves
    within its travel and speed (:func:`winch_step`), and the plant feels the moment the canopy's
    aerodynamics make of those deflections. On the 9-DOF plant this is the model's own moment at
    the current state; on the second-order plant (which has no aerodynamics) it is the 9-DOF trim's
    control effectiveness, a constant matrix.

**Geometry** (:class:`BrakeChain`): a drum (or servo arm) of radius ``r`` turning at most ``omega``
pulls the line at ``r omega``; a line pull of ``line_travel_m`` is full deflection, so the
deflection rate is at most ``r omega / line_travel_m`` per second, and the travel is
``[0, max_deflection]``.

**Allocation** (:func:`allocate_brakes`), named: *local inversion of the canopy's control
effectiveness by bounded weighted least squares*. ``B = d M_A / d(dL, dR)`` (3 x 2) is the
derivative of the canopy's aerodynamic moment at the current state (:func:`brake_effectiveness`,
by differences; the model's moment is affine in each deflection, so the difference is exact). The
deflections ``d`` minimise ``sum_i w_i (B_i (d - d0) - tau_i)^2 + eps s^2 |d - d0|^2`` over the box
of what the chain can reach in one step (travel and rate), ``d0`` the trim deflections, ``w`` the
scenario's tracked axes, ``s^2 = sum_i w_i |B_i|^2`` and ``eps`` a small regularisation that returns
the brakes to trim when no torque is asked. With two unknowns the box-constrained problem is solved
exactly in closed form: the unconstrained minimiser if it lies in the box, else the best of the
four edge minimisers (a convex quadratic's minimum over a box lies in its interior or on an edge).
``tests/test_brakes.py`` checks it against ``scipy.optimize.lsq_linear``.

The torque the allocation achieves, ``B (d - d0)``, is the *applied* torque: it is what the law and
the SMDO see (the compiled stack's ``previous_torque``), not the command.

**What brakes can control.** Asymmetric deflection ``dR - dL`` turns the canopy: it makes a yaw
moment (``Cnda``) and, coupled to it in a fixed ratio, a roll moment (``Clda``); there is one
asymmetric input for those two axes. Symmetric deflection changes lift and drag (``CLds``,
``CDds``), hence glide and, through the lines, the pitch of the system, but in the model it makes
no moment about the canopy's CG (no ``Cmds``). The paper's three-axis torque is therefore realised
on yaw (the axis its experiments track) with the roll that comes with it; the other axes receive
what the chain happens to make.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
from annotated_types import Gt, Interval
from numba import njit
from numpy.typing import NDArray
from pydantic import ConfigDict

from hil.core.plants import nine_dof_kernel as kernel

FloatArray = NDArray[np.float64]
_STRICT = ConfigDict(extra="forbid", strict=True)

IDEAL, LIMITED, BRAKES = 0, 1, 2
ACTUATIONS = {"ideal": IDEAL, "limited": LIMITED, "brakes": BRAKES}
Actuation = Literal["ideal", "limited", "brakes"]
REGULARISATION = 1e-6  # eps of the allocation's cost
DIFFERENCE_STEP = 0.01  # the deflection step of brake_effectiveness (exact: the moment is affine)


@dataclass(frozen=True)
class BrakeChain:
    """Servo -> line -> deflection: a drum (winch) or an arm (servo) pulling each brake line.

    ``line_travel_m``: the line pull that gives full deflection (1); ``max_deflection``: the travel
    limit; ``drum_radius_m`` and ``max_speed_rad_s``: the drum's (or arm's) radius and top speed."""

    __pydantic_config__ = _STRICT
    kind: Literal["winch", "servo"]
    line_travel_m: Annotated[float, Gt(0)]
    drum_radius_m: Annotated[float, Gt(0)]
    max_speed_rad_s: Annotated[float, Gt(0)]
    max_deflection: Annotated[float, Interval(gt=0, le=1)] = 1.0
    source: str = ""

    @property
    def line_speed_m_s(self) -> float:
        return self.drum_radius_m * self.max_speed_rad_s

    @property
    def deflection_rate_per_s(self) -> float:
        """The fastest the deflection can change (1/s)."""
        return self.line_speed_m_s / self.line_travel_m

    def deflection(self, drum_angle_rad: float) -> float:
        """The deflection of a drum angle (0: line slack at trim), within the travel."""
        return min(max(self.drum_radius_m * drum_angle_rad / self.line_travel_m, 0.0), self.max_deflection)


# the parameters of one actuation stage
ACTUATION = np.dtype(
    [
        ("kind", np.int64),  # IDEAL, LIMITED or BRAKES
        ("torque_limit", np.float64),  # LIMITED: |tau_i| at most this (N m); 0: none
        ("torque_rate_limit", np.float64),  # LIMITED: |d tau_i / dt| at most this (N m/s); 0: none
        ("max_deflection", np.float64),  # BRAKES: the travel [0, max_deflection]
        ("deflection_rate", np.float64),  # BRAKES: |d delta / dt| at most this (1/s)
        ("trim_brakes", np.float64, (2,)),  # d0: the deflections of trim (left, right)
        ("weights", np.float64, (3,)),  # w: the axes the allocation serves
        ("local", np.bool_),  # BRAKES: B at the current 9-DOF state (else the constant below)
        ("trim_effectiveness", np.float64, (3, 2)),  # B at trim (the second-order plant's)
    ],
    align=True,
)
# its state
ACTUATION_STATE = np.dtype(
    [
        ("brakes", np.float64, (2,)),  # the deflections now (left, right)
        ("applied", np.float64, (3,)),  # the torque applied on the last step (N m)
        ("effectiveness", np.float64, (3, 2)),  # B of the last step
        ("saturated_steps", np.int64),  # steps on which the applied torque fell short of the command
    ],
    align=True,
)


@njit(cache=True)
def canopy_moment(
    t: float, x: FloatArray, brakes: FloatArray, model: kernel.Record, panels: np.ndarray
) -> tuple[float, float, float]:
    """The canopy's aerodynamic moment about its CG (p axes) at state ``x`` with ``brakes``: the
    ``M_Ap`` of the parafoil moment row (``model``: a MODEL record, ``panels``: its PANEL rows)."""
    params = model.parameters
    if not params.aerodynamics_on:
        return 0.0, 0.0, 0.0
    a, v, w = kernel.ATTITUDE_P, kernel.VELOCITY, kernel.RATE_P
    tp = kernel.direction_cosines(x[a], x[a + 1], x[a + 2])
    wind, _ = kernel.wind_at(t, params)
    rel = (x[v] - wind[0], x[v + 1] - wind[1], x[v + 2] - wind[2])
    wp = (x[w], x[w + 1], x[w + 2])
    rp = model.joint_to_parafoil_cg
    va = (
        tp[0, 0] * rel[0] + tp[0, 1] * rel[1] + tp[0, 2] * rel[2] + (wp[1] * rp[2] - wp[2] * rp[1]),
        tp[1, 0] * rel[0] + tp[1, 1] * rel[1] + tp[1, 2] * rel[2] + (wp[2] * rp[0] - wp[0] * rp[2]),
        tp[2, 0] * rel[0] + tp[2, 1] * rel[1] + tp[2, 2] * rel[2] + (wp[0] * rp[1] - wp[1] * rp[0]),
    )
    _, moment = kernel.canopy_loads(va, wp, brakes, params, model.coefficients, panels)
    return moment


@njit(cache=True)
def brake_effectiveness(
    t: float,
    x: FloatArray,
    brakes: FloatArray,
    model: kernel.Record,
    panels: np.ndarray,
    out: FloatArray,
) -> None:
    """``B = d M_Ap / d(dL, dR)`` (3 x 2) at state ``x`` and deflections ``brakes``, into ``out``:
    a difference of :func:`canopy_moment` towards the inside of ``[0, 1]``."""
    base = canopy_moment(t, x, brakes, model, panels)
    probe = np.empty(2)
    for j in range(2):
        probe[0], probe[1] = brakes[0], brakes[1]
        step = DIFFERENCE_STEP if brakes[j] + DIFFERENCE_STEP <= 1.0 else -DIFFERENCE_STEP
        probe[j] += step
        moved = canopy_moment(t, x, probe, model, panels)
        for i in range(3):
            out[i, j] = (moved[i] - base[i]) / step


@njit(cache=True, inline="always")
def _cost(h00: float, h01: float, h11: float, g0: float, g1: float, d0: float, d1: float) -> float:
    return 0.5 * (h00 * d0 * d0 + 2.0 * h01 * d0 * d1 + h11 * d1 * d1) - g0 * d0 - g1 * d1


@njit(cache=True)
def allocate_brakes(
    effectiveness: FloatArray,
    torque: FloatArray,
    weights: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    out: FloatArray,
) -> None:
    """The deflection changes ``u = d - d0`` (2) in the box ``[lower, upper]`` minimising
    ``sum_i w_i (B_i u - tau_i)^2 + eps s^2 |u|^2`` (module docstring), into ``out``; exact."""
    scale = 0.0
    for i in range(3):
        scale += weights[i] * (effectiveness[i, 0] ** 2 + effectiveness[i, 1] ** 2)
    ridge = REGULARISATION * max(scale, 1e-300)
    # the quadratic 1/2 u'Hu - g'u with H = B'WB + ridge I, g = B'W tau
    h00, h01, h11, g0, g1 = ridge, 0.0, ridge, 0.0, 0.0
    for i in range(3):
        b0, b1, w = effectiveness[i, 0], effectiveness[i, 1], weights[i]
        h00 += w * b0 * b0
        h01 += w * b0 * b1
        h11 += w * b1 * b1
        g0 += w * b0 * torque[i]
        g1 += w * b1 * torque[i]
    det = h00 * h11 - h01 * h01
    u0 = (h11 * g0 - h01 * g1) / det
    u1 = (h00 * g1 - h01 * g0) / det
    if lower[0] <= u0 <= upper[0] and lower[1] <= u1 <= upper[1]:
        out[0], out[1] = u0, u1
        return
    best = math.inf
    for edge in range(4):
        if edge < 2:  # u0 held at a bound, u1 free
            a = lower[0] if edge == 0 else upper[0]
            b = min(max((g1 - h01 * a) / h11, lower[1]), upper[1])
        else:  # u1 held at a bound, u0 free
            b = lower[1] if edge == 2 else upper[1]
            a = min(max((g0 - h01 * b) / h00, lower[0]), upper[0])
        cost = _cost(h00, h01, h11, g0, g1, a, b)
        if cost < best:
            best = cost
            out[0], out[1] = a, b


@njit(cache=True)
def winch_step(p: np.record, brakes: FloatArray, commanded: FloatArray, dt: float) -> None:
    """Move the deflections ``brakes`` towards ``commanded`` at most ``deflection_rate dt``, within
    ``[0, max_deflection]`` (the chain enforces its limits whatever it is asked)."""
    reach = p.deflection_rate * dt
    for j in range(2):
        target = commanded[j] if math.isfinite(commanded[j]) else brakes[j]
        moved = min(max(target, brakes[j] - reach), brakes[j] + reach)
        brakes[j] = min(max(moved, 0.0), p.max_deflection)


@njit(cache=True)
def actuation_step(
    p: np.record,
    st: np.record,
    command: FloatArray,
    dt: float,
    applied: FloatArray,
) -> None:
    """One step of the actuation ``p`` on the torque ``command``: the torque ``applied`` (3) and, for
    brakes, the new deflections in ``st.brakes``. For brakes on the 9-DOF, ``st.effectiveness`` must
    hold ``B`` at the current state (:func:`brake_effectiveness`) before the call."""
    short = False
    if p.kind == IDEAL:
        for i in range(3):
            applied[i] = command[i]
    elif p.kind == LIMITED:
        reach = p.torque_rate_limit * dt
        for i in range(3):
            value = command[i] if math.isfinite(command[i]) else 0.0
            if p.torque_rate_limit > 0:
                value = min(max(value, st.applied[i] - reach), st.applied[i] + reach)
            if p.torque_limit > 0:
                value = min(max(value, -p.torque_limit), p.torque_limit)
            short = short or abs(value - command[i]) > 1e-9 * (1.0 + abs(command[i]))
            applied[i] = value
    else:
        b = st.effectiveness
        if not p.local:
            for i in range(3):
                for j in range(2):
                    b[i, j] = p.trim_effectiveness[i, j]
        reach = p.deflection_rate * dt
        lower, upper, change, target = np.empty(2), np.empty(2), np.empty(2), np.empty(2)
        for j in range(2):
            d0 = p.trim_brakes[j]
            lower[j] = max(0.0, st.brakes[j] - reach) - d0
            upper[j] = min(p.max_deflection, st.brakes[j] + reach) - d0
            upper[j] = max(upper[j], lower[j])
        safe = np.empty(3)
        for i in range(3):
            safe[i] = command[i] if math.isfinite(command[i]) else 0.0
        allocate_brakes(b, safe, p.weights, lower, upper, change)
        for j in range(2):
            target[j] = p.trim_brakes[j] + change[j]
        winch_step(p, st.brakes, target, dt)
        for i in range(3):
            value = 0.0
            for j in range(2):
                value += b[i, j] * (st.brakes[j] - p.trim_brakes[j])
            applied[i] = value
            if p.weights[i] > 0:
                short = short or abs(value - command[i]) > 1e-6 * (1.0 + abs(command[i]))
    for i in range(3):
        st.applied[i] = applied[i]
    if short:
        st.saturated_steps += 1


def brake_envelope(effectiveness: np.ndarray, chain: BrakeChain, weights: np.ndarray) -> tuple[float, float]:
    """The largest torque (N m) and torque rate (N m/s) the brakes make on the served axes at trim:
    the ``limited`` actuation's defaults.

    With ``|B_ij| = b`` per brake (the two brakes' columns are equal and opposite at a symmetric
    trim) and the brakes slack at trim, one brake pulled fully makes ``b max_deflection``: the
    torque limit. The fastest change is a reversal, one brake released while the other is pulled,
    both at the chain's full deflection rate ``r``: ``2 b r``. A ``limited`` torque slewed at only
    ``b r`` (one brake moving) is slower than the brakes it stands for: it cannot reverse as they
    do (under fault (d) it diverges where the brakes hold). The heavy set: ``b = 9.2e3 N m``,
    ``r = 0.5 /s``, so 9.2e3 N m and 9.2e3 N m/s."""
    served = np.asarray(weights, float) > 0
    rows = np.abs(np.asarray(effectiveness))[served] if served.any() else np.abs(np.asarray(effectiveness))
    per_brake = float(rows.max()) if rows.size else 0.0
    return per_brake * chain.max_deflection, 2.0 * per_brake * chain.deflection_rate_per_s


def actuation_parameters(
    kind: str,
    chain: BrakeChain | None = None,
    trim_effectiveness: np.ndarray | None = None,
    trim_brakes: np.ndarray | None = None,
    weights: np.ndarray | None = None,
    local: bool = False,
    torque_limit_Nm: float | None = None,
    torque_rate_Nm_s: float | None = None,
) -> np.ndarray:
    """The ``ACTUATION`` record (one-element array) of ``kind`` (``ideal``, ``limited``, ``brakes``)."""
    if kind not in ACTUATIONS:
        raise ValueError(f"unknown actuation {kind!r}; choose from {sorted(ACTUATIONS)}")
    rec = np.zeros(1, ACTUATION)
    p = rec[0]
    p["kind"] = ACTUATIONS[kind]
    p["weights"] = np.ones(3) if weights is None else np.asarray(weights, float)
    p["trim_brakes"] = np.zeros(2) if trim_brakes is None else np.asarray(trim_brakes, float)
    if trim_effectiveness is not None:
        p["trim_effectiveness"] = trim_effectiveness
    p["local"] = local
    if kind != "ideal":
        if chain is None:
            raise ValueError(f"the {kind!r} actuation needs the parameter set's [brakes] chain")
        p["max_deflection"] = chain.max_deflection
        p["deflection_rate"] = chain.deflection_rate_per_s
    if kind == "limited":
        assert chain is not None and trim_effectiveness is not None
        limit, rate = brake_envelope(trim_effectiveness, chain, p["weights"])
        if (
            torque_limit_Nm is not None
        ):  # a given limit, reversed (-limit to +limit) in the chain's full-travel time
            limit, rate = (
                torque_limit_Nm,
                2.0 * torque_limit_Nm * chain.deflection_rate_per_s / chain.max_deflection,
            )
        p["torque_limit"] = limit
        p["torque_rate_limit"] = rate if torque_rate_Nm_s is None else torque_rate_Nm_s
    return rec


REACH_MARGIN = 10.0
"""How far beyond its trim envelope an honest plant's applied torque may go (:func:`applied_reach`):
the brakes' moments scale with the dynamic pressure, and 10 times the trim's is 3.2 times the trim
glide's speed, a dive no canopy flies."""


def applied_reach(params: np.ndarray) -> float:
    """The largest torque per axis (N m) an honest plant can report as applied under the
    ``ACTUATION`` record ``params``: ``limited``: its torque limit; ``brakes``: both brakes' trim
    effectiveness at full deflection, times :data:`REACH_MARGIN`; ``ideal``: no bound (``inf``).
    A STATE claiming more is implausible (the controller's gate, docs/integrity.md)."""
    p = params[0]
    if p["kind"] == LIMITED:
        return float(p["torque_limit"])
    if p["kind"] == BRAKES:
        per_axis = np.abs(p["trim_effectiveness"]).sum(axis=1) * p["max_deflection"]
        return float(REACH_MARGIN * per_axis.max())
    return math.inf


def initial_actuation_state(params: np.ndarray) -> np.ndarray:
    """The ``ACTUATION_STATE`` (one-element array) at trim."""
    state = np.zeros(1, ACTUATION_STATE)
    state["brakes"] = params["trim_brakes"]
    state["effectiveness"] = params["trim_effectiveness"]
    return state
