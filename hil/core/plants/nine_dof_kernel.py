"""Compiled right-hand side of the 9-DOF parafoil-substage model (paper (1); ANCHORS "9-DOF model").

Two rigid bodies, the parafoil ``p`` (canopy with lines, enclosed air and apparent mass) and the
substage ``b``, joined at the confluence point ``C``. Formulation after Slegers & Costello (2003,
Eq. 4) and Montalvo & Costello (2015, Eq. 17), written here from the physics, not copied:

State (18), in this order (offsets of its 3-vectors: ``POSITION`` ... ``RATE_B`` below)::

    x[0:3]   position of C, inertial NED (m)                   POSITION
    x[3:6]   Euler angles of p (roll, pitch, yaw; 3-2-1)       ATTITUDE_P
    x[6:9]   Euler angles of b                                 ATTITUDE_B
    x[9:12]  velocity of C, inertial NED (m/s)                 VELOCITY
    x[12:15] body rates of p (rad/s, p axes)                   RATE_P
    x[15:18] body rates of b (rad/s, b axes)                   RATE_B

Unknowns of the one 12x12 linear solve per derivative: ``z = [dw_b, dw_p, a_C, F_C]`` with ``F_C``
the joint force on the substage (inertial axes; the parafoil feels ``-F_C``), at the offsets
``Z_DW_B``, ``Z_DW_P``, ``Z_A_C``, ``Z_F_C``. Rows:

1. substage force (b axes)::

       m_b (T_b a_C - r_b x dw_b) - T_b F_C = F_Ab + m_b g T_b e3 - m_b w_b x (w_b x r_b)

2. parafoil force (p axes), Kirchhoff form with apparent mass ``I_F`` at the canopy CG::

       (m_p I + I_F)(T_p a_C - r_p x dw_p) + T_p F_C
           = F_Ap + m_w g T_p e3 - m_p w_p x (w_p x r_p)
             + I_F (w_p x T_p (v_C - W) + T_p dW/dt) - w_p x (I_F v_a)

3. substage moment about its CG::

       I_b dw_b + r_b x (T_b F_C) = M_C e3 - w_b x I_b w_b

4. parafoil moment about its CG::

       J_p dw_p - r_p x (T_p F_C) = M_Ap + tau - T_p T_b^T M_C e3 - w_p x J_p w_p - v_a x I_F v_a

``m_p`` is the parafoil's inertial mass (structure plus enclosed air), ``m_w`` its weight mass
(structure only: buoyancy cancels the enclosed air's weight), ``J_p = I_p + I_M`` with the apparent
inertia ``I_M``, ``v_a`` the canopy CG's air-relative velocity in p axes, ``W`` the wind.
``tau`` (the seed's control torque plus ``tau_d``) acts in the parafoil moment row (paper (1)).
Joint moment (ANCHORS): ``M_C = K (psi_p - psi_b) + C (dpsi_p - dpsi_b)`` about the substage z axis.

Simplifications, stated: the apparent mass acts at the canopy CG (no separate apparent-mass
centre, no spanwise-camber coupling ``I_H``); a time-varying wind adds the ``dW/dt`` term above but
no Froude-Krylov (fluid acceleration) force.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

from hil.core.plausibility import state_code

FloatArray = NDArray[np.float64]
Vec3 = tuple[float, float, float]
Vector = Vec3 | FloatArray  # a 3-vector: the kernels pass tuples, the batch simulator array rows

# The state x: offsets of its 3-vectors (the layout above), and its size.
POSITION, ATTITUDE_P, ATTITUDE_B, VELOCITY, RATE_P, RATE_B = 0, 3, 6, 9, 12, 15
N_STATE = 18
# The unknowns z of the 12x12 solve: offsets of dw_b, dw_p, a_C and F_C.
Z_DW_B, Z_DW_P, Z_A_C, Z_F_C = 0, 3, 6, 9


def part(x: FloatArray, offset: int) -> FloatArray:
    """The 3-vector of ``x`` at ``offset``, a view (Python code; the kernels read tuples)."""
    return x[offset : offset + 3]


# The model's records (built by hil.core.plants.nine_dof.NineDofModel). The kernels called from
# Python (solve_accelerations, derivative, rk4_step, rk4_into, run_steps) take the model as a 0-d
# MODEL array and the panels as a PANEL array, and read the record as ``model[()]``: numba
# dispatches a record scalar (numpy.record) about 4 us slower than a 0-d array. The helpers take
# the records themselves and read them by field, ``params.air_density``.


def _record(fields: list[tuple[Any, ...]]) -> np.dtype[np.void]:
    """An aligned structured dtype whose elements are ``numpy.record``: read by attribute in the
    interpreter (``NUMBA_DISABLE_JIT=1``, bench/bench_nine_dof.py) as in numba."""
    return np.dtype((np.record, np.dtype(fields, align=True)))


# The model's scalar parameters.
PARAMETERS = _record(
    [
        ("mass_substage", np.float64),  # m_b (kg)
        ("mass_parafoil", np.float64),  # m_p, inertial: structure plus enclosed air (kg)
        ("mass_parafoil_structure", np.float64),  # m_w, what weighs: buoyancy cancels the air (kg)
        ("gravity", np.float64),  # g (m/s^2)
        ("air_density", np.float64),  # rho (kg/m^3)
        ("area", np.float64),  # canopy reference area S (m^2)
        ("span", np.float64),  # b (m)
        ("chord", np.float64),  # c (m)
        ("rigging_cos", np.float64),  # cos, sin of the rigging angle (p axes to canopy axes)
        ("rigging_sin", np.float64),
        ("payload_drag", np.float64),  # drag area times drag coefficient of the substage, S_b CD_b (m^2)
        ("joint_stiffness", np.float64),  # K of M_C (N m/rad)
        ("joint_damping", np.float64),  # C of M_C (N m s/rad)
        ("wind", np.float64, (3,)),  # constant wind, inertial NED (m/s)
        ("gust", np.float64, (3,)),  # amplitude of the 1-cosine gust, inertial NED (m/s)
        ("gust_start", np.float64),  # (s)
        ("gust_duration", np.float64),  # (s); 0 = no gust
        ("aerodynamics_on", np.bool_),  # False: no aerodynamic loads at all
        ("panels", np.int64),  # 0 = single-point aerodynamics; else the number of PANEL rows
    ]
)
# The aerodynamic coefficients (ANCHORS "Aerodynamics, single point"; the multi-panel polar uses
# CL0 CLa CLds CD0 CDa2 CDds Cm0), per rad and per unit brake deflection, named as in the parameter
# set (hil.core.parafoil.params).
COEFFICIENT_NAMES = "CL0 CLa CLds CD0 CDa2 CDds CYb Clb Clp Clr Clda Cm0 Cma Cmq Cnb Cnp Cnr Cnda".split()
AERO_COEFFICIENTS = _record([(name, np.float64) for name in COEFFICIENT_NAMES])
# The whole model: the two records above and the mass properties.
MODEL = _record(
    [
        ("parameters", PARAMETERS),
        ("coefficients", AERO_COEFFICIENTS),
        ("inertia_substage", np.float64, (3, 3)),  # I_b about the substage CG, b axes (kg m^2)
        ("inertia_parafoil", np.float64, (3, 3)),  # J_p = I_p + I_M about the canopy CG, p axes (kg m^2)
        ("apparent_mass", np.float64, (3, 3)),  # I_F, p axes (kg)
        ("joint_to_substage_cg", np.float64, (3,)),  # r_b, b axes (m)
        ("joint_to_parafoil_cg", np.float64, (3,)),  # r_p, p axes (m)
    ]
)
# One canopy panel of the multi-panel aerodynamics (none for single-point).
PANEL = _record(
    [
        ("position", np.float64, (3,)),  # centre relative to the canopy CG, p axes (m)
        ("axes", np.float64, (3, 3)),  # rotation p axes -> panel axes
        ("brake_weights", np.float64, (2,)),  # deflection per unit left, right brake
    ]
)

Record = Any  # one record of the dtypes above (numba: a Record; Python: a numpy.record)
RecordArray = NDArray[np.record]  # an array of them: the 0-d MODEL, the (n,) PANEL rows


@njit(cache=True, inline="always")
def _cross(a0: float, a1: float, a2: float, b0: float, b1: float, b2: float) -> Vec3:
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@njit(cache=True, inline="always")
def _mv(m: FloatArray, v: Vector) -> Vec3:
    """``m @ v`` for a 3x3 matrix as a tuple, by explicit sums (numba's ``@`` calls BLAS: ~0.2 us
    each, and an array result is a heap allocation)."""
    return (
        m[0, 0] * v[0] + m[0, 1] * v[1] + m[0, 2] * v[2],
        m[1, 0] * v[0] + m[1, 1] * v[1] + m[1, 2] * v[2],
        m[2, 0] * v[0] + m[2, 1] * v[1] + m[2, 2] * v[2],
    )


@njit(cache=True, inline="always")
def _mm_into(a: FloatArray, b: FloatArray, out: FloatArray) -> None:
    """``out = a @ b`` for 3x3 matrices."""
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]


@njit(cache=True)
def solve_into(a: FloatArray, b: FloatArray) -> None:
    """Solve ``a z = b`` by Gaussian elimination with partial pivoting; ``a`` is overwritten and
    ``b`` becomes ``z`` (back substitution from the last row, in place: no allocation).

    For the 12x12 system of :func:`solve_accelerations` this costs ~0.3 us, against ~2 us for
    ``np.linalg.solve`` (LAPACK through numba copies, checks and allocates on every call).
    """
    n = b.shape[0]
    for col in range(n):
        pivot = col
        best = abs(a[col, col])
        for row in range(col + 1, n):
            if abs(a[row, col]) > best:
                best = abs(a[row, col])
                pivot = row
        if pivot != col:
            for j in range(col, n):
                a[col, j], a[pivot, j] = a[pivot, j], a[col, j]
            b[col], b[pivot] = b[pivot], b[col]
        inverse = 1.0 / a[col, col]
        for row in range(col + 1, n):
            factor = a[row, col] * inverse
            if factor != 0.0:
                for j in range(col + 1, n):
                    a[row, j] -= factor * a[col, j]
                b[row] -= factor * b[col]
    for row in range(n - 1, -1, -1):
        total = b[row]
        for j in range(row + 1, n):
            total -= a[row, j] * b[j]
        b[row] = total / a[row, row]


@njit(cache=True)
def direction_cosines(phi: float, theta: float, psi: float) -> FloatArray:
    """``T``: inertial (NED) to body, 3-2-1 Euler sequence."""
    t = np.empty((3, 3))
    direction_cosines_into(phi, theta, psi, t)
    return t


@njit(cache=True, inline="always")
def direction_cosines_into(phi: float, theta: float, psi: float, t: FloatArray) -> None:
    """:func:`direction_cosines` into the 3x3 ``t``."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    t[0, 0] = ct * cp
    t[0, 1] = ct * sp
    t[0, 2] = -st
    t[1, 0] = sf * st * cp - cf * sp
    t[1, 1] = sf * st * sp + cf * cp
    t[1, 2] = sf * ct
    t[2, 0] = cf * st * cp + sf * sp
    t[2, 1] = cf * st * sp - sf * cp
    t[2, 2] = cf * ct


@njit(cache=True)
def euler_rates(phi: float, theta: float, w0: float, w1: float, w2: float) -> Vec3:
    """``d(phi, theta, psi)/dt`` from body rates (3-2-1 kinematics)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, tt = math.cos(theta), math.tan(theta)
    return (
        w0 + (sf * w1 + cf * w2) * tt,
        cf * w1 - sf * w2,
        (sf * w1 + cf * w2) / ct,
    )


@njit(cache=True)
def wind_at(t: float, params: Record) -> tuple[Vec3, Vec3]:
    """Wind (inertial) and its time derivative: constant part plus an optional 1-cosine gust;
    ``params``: a PARAMETERS record."""
    wind, gust = params.wind, params.gust
    duration = params.gust_duration
    if duration > 0.0:
        s = (t - params.gust_start) / duration
        if 0.0 <= s <= 1.0:
            shape = 0.5 * (1.0 - math.cos(2.0 * math.pi * s))
            slope = math.pi * math.sin(2.0 * math.pi * s) / duration
            gusty = (wind[0] + gust[0] * shape, wind[1] + gust[1] * shape, wind[2] + gust[2] * shape)
            return gusty, (gust[0] * slope, gust[1] * slope, gust[2] * slope)
    return (wind[0], wind[1], wind[2]), (0.0, 0.0, 0.0)


@njit(cache=True)
def canopy_loads(
    va: Vec3, wp: Vec3, brakes: FloatArray, params: Record, aero: Record, panels: RecordArray
) -> tuple[Vec3, Vec3]:
    """Aerodynamic force and moment on the canopy about its CG, in p axes; ``params``: PARAMETERS,
    ``aero``: AERO_COEFFICIENTS, ``panels``: the PANEL rows.

    Single point (``params.panels == 0``): the coefficient model of ANCHORS in canopy axes (p axes
    turned by the rigging angle). Multi-panel: each panel has its own position on the arc, its own
    axes (rigging and cant), local velocity ``v_a + w x r_i`` and the per-panel lift and drag
    polar; the brakes deflect the outer panels; the moment is the sum of ``r_i x F_i``.
    """
    rho = params.air_density
    d_left, d_right = brakes[0], brakes[1]
    n_panels = params.panels
    if n_panels == 0:
        c, s = params.rigging_cos, params.rigging_sin
        u = c * va[0] - s * va[2]
        v = va[1]
        w = s * va[0] + c * va[2]
        p = c * wp[0] - s * wp[2]
        q = wp[1]
        r = s * wp[0] + c * wp[2]
        speed = math.sqrt(u * u + v * v + w * w)
        if speed < 1e-6:
            return (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        alpha = math.atan2(w, u)
        beta = math.asin(max(-1.0, min(1.0, v / speed)))
        d_sym = min(d_left, d_right)
        d_asym = d_right - d_left
        cl = aero.CL0 + aero.CLa * alpha + aero.CLds * d_sym
        cd = aero.CD0 + aero.CDa2 * alpha * alpha + aero.CDds * d_sym
        cy = aero.CYb * beta
        b, ch = params.span, params.chord
        c_roll = aero.Clb * beta + b / (2.0 * speed) * (aero.Clp * p + aero.Clr * r) + aero.Clda * d_asym
        c_pitch = aero.Cm0 + aero.Cma * alpha + ch / (2.0 * speed) * aero.Cmq * q
        c_yaw = aero.Cnb * beta + b / (2.0 * speed) * (aero.Cnp * p + aero.Cnr * r) + aero.Cnda * d_asym
        half_rho_s = 0.5 * rho * params.area
        fx = half_rho_s * speed * (cl * w - cd * u)
        fy = half_rho_s * speed * (-cd * v) + half_rho_s * speed * speed * cy
        fz = half_rho_s * speed * (-cl * u - cd * w)
        qs = half_rho_s * speed * speed
        mx, my, mz = qs * b * c_roll, qs * ch * c_pitch, qs * b * c_yaw
        # back to p axes (transpose of the rigging rotation)
        force = (c * fx + s * fz, fy, -s * fx + c * fz)
        return force, (c * mx + s * mz, my, -s * mx + c * mz)
    f0, f1, f2, m0, m1, m2 = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    panel_area = params.area / n_panels
    ch = params.chord
    for i in range(n_panels):
        panel = panels[i]
        position, rot, weights = panel.position, panel.axes, panel.brake_weights
        rx, ry, rz = position[0], position[1], position[2]
        ex, ey, ez = _cross(wp[0], wp[1], wp[2], rx, ry, rz)
        vx, vy, vz = va[0] + ex, va[1] + ey, va[2] + ez
        u = rot[0, 0] * vx + rot[0, 1] * vy + rot[0, 2] * vz
        v = rot[1, 0] * vx + rot[1, 1] * vy + rot[1, 2] * vz
        w = rot[2, 0] * vx + rot[2, 1] * vy + rot[2, 2] * vz
        speed = math.sqrt(u * u + v * v + w * w)
        if speed < 1e-6:
            continue
        alpha = math.atan2(w, u)
        deflection = weights[0] * d_left + weights[1] * d_right
        cl = aero.CL0 + aero.CLa * alpha + aero.CLds * deflection
        cd = aero.CD0 + aero.CDa2 * alpha * alpha + aero.CDds * deflection
        k = 0.5 * rho * panel_area * speed
        fx = k * (cl * w - cd * u)
        fy = k * (-cd * v)
        fz = k * (-cl * u - cd * w)
        my = k * speed * ch * aero.Cm0
        # panel axes to p axes: rot^T
        gx = rot[0, 0] * fx + rot[1, 0] * fy + rot[2, 0] * fz
        gy = rot[0, 1] * fx + rot[1, 1] * fy + rot[2, 1] * fz
        gz = rot[0, 2] * fx + rot[1, 2] * fy + rot[2, 2] * fz
        f0 += gx
        f1 += gy
        f2 += gz
        mx, myy, mz = _cross(rx, ry, rz, gx, gy, gz)
        m0 += mx + rot[1, 0] * my
        m1 += myy + rot[1, 1] * my
        m2 += mz + rot[1, 2] * my
    return (f0, f1, f2), (m0, m1, m2)


@njit(cache=True, inline="always")
def _three(x: FloatArray, offset: int) -> Vec3:
    """The 3-vector of ``x`` at ``offset`` (``POSITION`` ... ``RATE_B``), as a tuple."""
    return x[offset], x[offset + 1], x[offset + 2]


@njit(cache=True)
def solve_accelerations(
    t: float, x: FloatArray, tau: FloatArray, brakes: FloatArray, model: RecordArray, panels: RecordArray
) -> tuple[FloatArray, float]:
    """Build the 12x12 system and solve it; return ``z = [dw_b, dw_p, a_C, F_C]`` and the joint moment.
    ``model``: the 0-d MODEL array; ``panels``: the PANEL rows."""
    m3, a, z = np.empty((N_M3, 3, 3)), np.empty((12, 12)), np.empty(12)
    m_c = accelerations_into(t, x, tau, brakes, model[()], panels, m3, a, z)
    return z, m_c


N_M3 = 9  # the 3x3 scratch matrices of accelerations_into


@njit(cache=True)
def accelerations_into(
    t: float,
    x: FloatArray,
    tau: FloatArray,
    brakes: FloatArray,
    model: Record,
    panels: RecordArray,
    m3: FloatArray,
    a: FloatArray,
    z: FloatArray,
) -> float:
    """:func:`solve_accelerations` without a heap allocation, on the MODEL record ``model``: ``z``
    (12) receives the solution, ``a`` (12x12) and ``m3`` (``N_M3`` x 3 x 3) are scratch; returns
    the joint moment ``M_C``.

    3-vectors are tuples: the batch simulator calls this four times per member and step.
    """
    params = model.parameters
    ib, jp, i_f = model.inertia_substage, model.inertia_parafoil, model.apparent_mass
    rb, rp = model.joint_to_substage_cg, model.joint_to_parafoil_cg
    phi_p, theta_p, psi_p = _three(x, ATTITUDE_P)
    phi_b, theta_b, psi_b = _three(x, ATTITUDE_B)
    tp, tb = m3[0], m3[1]
    direction_cosines_into(phi_p, theta_p, psi_p, tp)
    direction_cosines_into(phi_b, theta_b, psi_b, tb)
    wp = _three(x, RATE_P)
    wb = _three(x, RATE_B)
    v_c = _three(x, VELOCITY)
    wind, wind_rate = wind_at(t, params)
    rel = (v_c[0] - wind[0], v_c[1] - wind[1], v_c[2] - wind[2])
    g = params.gravity
    m_b, m_p, m_w = params.mass_substage, params.mass_parafoil, params.mass_parafoil_structure

    # air-relative velocity of each CG, body axes
    tp_rel = _mv(tp, rel)
    wxr_p = _cross(wp[0], wp[1], wp[2], rp[0], rp[1], rp[2])
    va = (tp_rel[0] + wxr_p[0], tp_rel[1] + wxr_p[1], tp_rel[2] + wxr_p[2])
    wxr_b = _cross(wb[0], wb[1], wb[2], rb[0], rb[1], rb[2])
    tb_rel = _mv(tb, rel)
    vb = (tb_rel[0] + wxr_b[0], tb_rel[1] + wxr_b[1], tb_rel[2] + wxr_b[2])

    # loads
    if params.aerodynamics_on:
        f_ap, m_ap = canopy_loads(va, wp, brakes, params, model.coefficients, panels)
        speed_b = math.sqrt(vb[0] * vb[0] + vb[1] * vb[1] + vb[2] * vb[2])
        drag = -0.5 * params.air_density * params.payload_drag * speed_b
        f_ab = (drag * vb[0], drag * vb[1], drag * vb[2])
    else:
        f_ap = (0.0, 0.0, 0.0)
        m_ap = (0.0, 0.0, 0.0)
        f_ab = (0.0, 0.0, 0.0)

    _, _, psi_rate_p = euler_rates(phi_p, theta_p, wp[0], wp[1], wp[2])
    _, _, psi_rate_b = euler_rates(phi_b, theta_b, wb[0], wb[1], wb[2])
    m_c: float = params.joint_stiffness * (psi_p - psi_b) + params.joint_damping * (psi_rate_p - psi_rate_b)

    rhs = z
    # skew matrices: skew(r) y = r x y
    sb, sp, mf = m3[2], m3[3], m3[4]
    for r, m in ((rb, sb), (rp, sp)):
        m[0, 0], m[0, 1], m[0, 2] = 0.0, -r[2], r[1]
        m[1, 0], m[1, 1], m[1, 2] = r[2], 0.0, -r[0]
        m[2, 0], m[2, 1], m[2, 2] = -r[1], r[0], 0.0
    for i in range(3):
        for j in range(3):
            mf[i, j] = i_f[i, j]
        mf[i, i] += m_p
    sb_tb, sp_tp, mf_sp, mf_tp = m3[5], m3[6], m3[7], m3[8]
    _mm_into(sb, tb, sb_tb)
    _mm_into(sp, tp, sp_tp)
    _mm_into(mf, sp, mf_sp)
    _mm_into(mf, tp, mf_tp)

    wwr_b = _cross(wb[0], wb[1], wb[2], wxr_b[0], wxr_b[1], wxr_b[2])
    wwr_p = _cross(wp[0], wp[1], wp[2], wxr_p[0], wxr_p[1], wxr_p[2])
    # apparent-mass terms of the parafoil force row
    w_x_rel = _cross(wp[0], wp[1], wp[2], tp_rel[0], tp_rel[1], tp_rel[2])
    tp_wind_rate = _mv(tp, wind_rate)
    am_known = _mv(
        i_f, (w_x_rel[0] + tp_wind_rate[0], w_x_rel[1] + tp_wind_rate[1], w_x_rel[2] + tp_wind_rate[2])
    )
    ifva = _mv(i_f, va)
    w_x_ifva = _cross(wp[0], wp[1], wp[2], ifva[0], ifva[1], ifva[2])
    munk = _cross(va[0], va[1], va[2], ifva[0], ifva[1], ifva[2])
    ibwb = _mv(ib, wb)
    jpwp = _mv(jp, wp)
    gyro_b = _cross(wb[0], wb[1], wb[2], ibwb[0], ibwb[1], ibwb[2])
    gyro_p = _cross(wp[0], wp[1], wp[2], jpwp[0], jpwp[1], jpwp[2])
    for i in range(3):
        rhs[i] = f_ab[i] + m_b * g * tb[i, 2] - m_b * wwr_b[i]
        rhs[3 + i] = f_ap[i] + m_w * g * tp[i, 2] - m_p * wwr_p[i] + am_known[i] - w_x_ifva[i]
        rhs[6 + i] = -gyro_b[i]
        # joint moment on p: -T_p T_b^T (M_C e3) = -M_C * (T_p row i . T_b row 2)
        tpb = tp[i, 0] * tb[2, 0] + tp[i, 1] * tb[2, 1] + tp[i, 2] * tb[2, 2]
        rhs[9 + i] = m_ap[i] + tau[i] - m_c * tpb - gyro_p[i] - munk[i]
    rhs[8] += m_c
    a[:, :] = 0.0
    for i in range(3):
        for j in range(3):
            # 1. substage force
            a[i, j] = -m_b * sb[i, j]
            a[i, 6 + j] = m_b * tb[i, j]
            a[i, 9 + j] = -tb[i, j]
            # 2. parafoil force
            a[3 + i, 3 + j] = -mf_sp[i, j]
            a[3 + i, 6 + j] = mf_tp[i, j]
            a[3 + i, 9 + j] = tp[i, j]
            # 3. substage moment
            a[6 + i, j] = ib[i, j]
            a[6 + i, 9 + j] = sb_tb[i, j]
            # 4. parafoil moment
            a[9 + i, 3 + j] = jp[i, j]
            a[9 + i, 9 + j] = -sp_tp[i, j]
    solve_into(a, rhs)
    return m_c


@njit(cache=True)
def derivative(
    t: float, x: FloatArray, tau: FloatArray, brakes: FloatArray, model: RecordArray, panels: RecordArray
) -> FloatArray:
    """``dx/dt`` of the 18-state model (``model``: the 0-d MODEL array; ``panels``: the PANEL rows)."""
    dx = np.empty(N_STATE)
    m3, a, z = np.empty((N_M3, 3, 3)), np.empty((12, 12)), np.empty(12)
    derivative_into(t, x, tau, brakes, model[()], panels, m3, a, z, dx)
    return dx


@njit(cache=True, inline="always")
def _euler_rates_into(x: FloatArray, attitude: int, rate: int, dx: FloatArray) -> None:
    """``dx`` at ``attitude``: the Euler angle rates of the angles at ``attitude`` and the body rates
    at ``rate``."""
    dx[attitude], dx[attitude + 1], dx[attitude + 2] = euler_rates(
        x[attitude], x[attitude + 1], x[rate], x[rate + 1], x[rate + 2]
    )


@njit(cache=True)
def derivative_into(
    t: float,
    x: FloatArray,
    tau: FloatArray,
    brakes: FloatArray,
    model: Record,
    panels: RecordArray,
    m3: FloatArray,
    a: FloatArray,
    z: FloatArray,
    dx: FloatArray,
) -> None:
    """:func:`derivative` into ``dx`` (18) on the MODEL record ``model``, with the scratch of
    :func:`accelerations_into`."""
    accelerations_into(t, x, tau, brakes, model, panels, m3, a, z)
    for i in range(3):
        dx[POSITION + i] = x[VELOCITY + i]
        dx[VELOCITY + i] = z[Z_A_C + i]
        dx[RATE_P + i] = z[Z_DW_P + i]
        dx[RATE_B + i] = z[Z_DW_B + i]
    _euler_rates_into(x, ATTITUDE_P, RATE_P, dx)
    _euler_rates_into(x, ATTITUDE_B, RATE_B, dx)


def rk4_workspace() -> tuple[FloatArray, FloatArray, FloatArray]:
    """Scratch for :func:`rk4_into`: ``(m3, a, v)``; ``v`` rows are k1-k4, the stage state, z."""
    return np.empty((N_M3, 3, 3)), np.empty((12, 12)), np.empty((6, N_STATE))


@njit(cache=True)
def rk4_step(
    t: float,
    x: FloatArray,
    dt: float,
    tau: FloatArray,
    brakes: FloatArray,
    model: RecordArray,
    panels: RecordArray,
) -> FloatArray:
    """One classical RK4 step with ``tau`` and ``brakes`` held (zero-order hold); a new state.
    ``model``: the 0-d MODEL array; ``panels``: the PANEL rows."""
    out = x.copy()
    m3, a, v = np.empty((N_M3, 3, 3)), np.empty((12, 12)), np.empty((6, N_STATE))
    rk4_into(t, out, dt, tau, brakes, model, panels, m3, a, v)
    return out


@njit(cache=True)
def rk4_into(
    t: float,
    x: FloatArray,
    dt: float,
    tau: FloatArray,
    brakes: FloatArray,
    model: RecordArray,
    panels: RecordArray,
    m3: FloatArray,
    a: FloatArray,
    v: FloatArray,
) -> None:
    """:func:`rk4_step` in place on ``x``, without a heap allocation (scratch: :func:`rk4_workspace`).
    The arithmetic is that of ``x + dt / 6 (k1 + 2 k2 + 2 k3 + k4)`` term by term."""
    k1, k2, k3, k4, xs, z = v[0], v[1], v[2], v[3], v[4], v[5, :12]
    record = model[()]
    half = 0.5 * dt
    derivative_into(t, x, tau, brakes, record, panels, m3, a, z, k1)
    for i in range(N_STATE):
        xs[i] = x[i] + half * k1[i]
    derivative_into(t + half, xs, tau, brakes, record, panels, m3, a, z, k2)
    for i in range(N_STATE):
        xs[i] = x[i] + half * k2[i]
    derivative_into(t + half, xs, tau, brakes, record, panels, m3, a, z, k3)
    for i in range(N_STATE):
        xs[i] = x[i] + dt * k3[i]
    derivative_into(t + dt, xs, tau, brakes, record, panels, m3, a, z, k4)
    sixth = dt / 6.0
    for i in range(N_STATE):
        x[i] = x[i] + sixth * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


@njit(cache=True)
def run_steps(
    t0: float,
    x: FloatArray,
    dt: float,
    steps: int,
    tau: FloatArray,
    brakes: FloatArray,
    model: RecordArray,
    panels: RecordArray,
) -> FloatArray:
    """``steps`` RK4 steps with constant inputs; returns the final state (used for trim searches)."""
    t = t0
    for _ in range(steps):
        x = rk4_step(t, x, dt, tau, brakes, model, panels)
        t += dt
    return x


@njit(cache=True)
def report_into(x: FloatArray, out: FloatArray) -> None:
    """The plant's rows of the STATE layout (:data:`hil.core.plants.base.REPORT`) of state ``x``
    into ``out`` rows 0-5: the parafoil's Euler attitude and its rate (:func:`euler_rates`, the
    measurement of :class:`~hil.core.plants.nine_dof.NineDofPlant`), the parafoil's body rates, the
    substage's attitude, the position and the velocity of the confluence point."""
    for j in range(3):
        out[0, j] = x[ATTITUDE_P + j]
        out[2, j] = x[RATE_P + j]
        out[3, j] = x[ATTITUDE_B + j]
        out[4, j] = x[POSITION + j]
        out[5, j] = x[VELOCITY + j]
    a, w = ATTITUDE_P, RATE_P
    out[1, 0], out[1, 1], out[1, 2] = euler_rates(x[a], x[a + 1], x[w], x[w + 1], x[w + 2])


@njit(cache=True)
def advance_checked(
    t: float,
    x: FloatArray,
    dt: float,
    torque: FloatArray,
    tau_d: FloatArray,
    brake_torque: FloatArray,
    brakes: FloatArray,
    model: RecordArray,
    panels: RecordArray,
    tau: FloatArray,
    workspace: FloatArray,
    a: FloatArray,
    v: FloatArray,
    limits: FloatArray,
) -> int:
    """One RK4 step in place on ``x`` under ``(torque + tau_d) - brake_torque`` (the arithmetic of
    ``NineDofPlant.step(torque + tau_d, dt)``), then the envelope check of the new state:
    :func:`hil.core.plausibility.state_code` of both bodies' attitudes and rates and the velocity,
    against ``limits`` (attitude, rate, speed). ``tau`` (3) is scratch; ``workspace``, ``a``, ``v``:
    :func:`rk4_workspace`."""
    for i in range(3):
        tau[i] = (torque[i] + tau_d[i]) - brake_torque[i]
    rk4_into(t, x, dt, tau, brakes, model, panels, workspace, a, v)
    return state_code(
        x[ATTITUDE_P : ATTITUDE_B + 3],
        x[RATE_P : RATE_B + 3],
        x[VELOCITY : VELOCITY + 3],
        limits[0],
        limits[1],
        limits[2],
    )
