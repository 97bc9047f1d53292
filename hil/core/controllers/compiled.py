"""The control stacks as one compiled step (numba): every law, the SMDO, the funnel, compensation.

Laws: FPBSMC (53) on the funnel of ``F(t)`` (26)-(34), and the baselines SMC (54), BSMC (56) and
PBC (57, on the funnel of ``rho(t)``), each with the optional SMDO (9)-(20) and the E1
compensation. The reference implementation is the Python one:
:class:`~hil.core.controllers.base.ControlStack` with the law classes, the
:class:`~hil.core.performance.Funnel` and the :class:`~hil.core.observer.SlidingModeDisturbanceObserver`.
This module computes the same step, operation for operation, in a single compiled call: the Python
stack spends about 130 us per step in numpy calls on 3-vectors, too much for a controller that must
answer within the plant's 1 ms step on a shared 2-core machine (measured on this machine;
``bench/bench_realtime.py`` reports the compiled step's ``controller_compute_us``).
``tests/test_compiled_controller.py`` holds the two equal over whole runs of every IV-B2 scenario.
The batch simulator (:mod:`hil.sim.batch`) calls :func:`control_step` for every member of a batch,
and :class:`CompiledStack` calls it for the scalar simulator and the real-time controller: one
compiled step over three records, the parameters (``CONTROL_PARAMETERS``), the state
(``CONTROL_STATE``) and the output (``CONTROL_OUTPUT``).

:class:`CompiledStack` has the interface of ``ControlStack`` (``step``, ``reset``,
``law.inertia``, ``rejected_measurements``, ``observer``), so it drops in wherever a control stack
is used.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from hil.core.controllers.base import ControlOutput
from hil.core.controllers.bsmc import BsmcGains
from hil.core.controllers.fpbsmc import FpbsmcGains
from hil.core.controllers.pbc import PbcGains
from hil.core.controllers.smc import SmcGains
from hil.core.observer import ObserverGains
from hil.core.performance import exponential_value, finite_time_value
from hil.core.plants.base import Measurement
from hil.core.references import ReferenceSample

FloatArray = NDArray[np.float64]
# The kernels take one record (``np.record``: a structured scalar whose fields are attributes, as
# numba's records are) or a one-element array of them (a block's, ``RecordArray``).
RecordArray = NDArray[np.void]
LawGains = FpbsmcGains | SmcGains | BsmcGains | PbcGains  # the gains of the law ``controller`` names

LAW_FPBSMC, LAW_SMC, LAW_BSMC, LAW_PBC = 0, 1, 2, 3
LAWS = {"fpbsmc": LAW_FPBSMC, "smc": LAW_SMC, "bsmc": LAW_BSMC, "pbc": LAW_PBC}
FINITE_TIME, EXPONENTIAL = 0, 1  # the funnel's profile: F(t) of (26), or rho(t) of (57)

# the parameters of one control stack
CONTROL_PARAMETERS = np.dtype(
    [
        ("law", np.int64),  # LAW_FPBSMC, LAW_SMC, LAW_BSMC or LAW_PBC
        ("inertia", np.float64, (3, 3)),  # the controller's Ip
        ("inverse_inertia", np.float64, (3, 3)),
        ("output_mask", np.float64, (3,)),  # the torque on the other axes is zero
        ("torque_limit", np.float64),  # 0: none
        ("printed_compensation", np.bool_),  # E1: subtract Ip^-1 D_hat (as printed) instead of D_hat
        # FPBSMC (53)
        ("c", np.float64),
        ("alpha2", np.float64),
        ("beta2", np.float64),
        ("exponent2", np.float64),  # p2 / q2
        ("lambda_", np.float64),
        ("mu", np.float64),
        ("boundary_layer", np.float64),  # Phi of sat
        # the funnel of the FPBSMC (F(t), (26)) or of the PBC (rho(t), (57)), and its breach policy
        ("funnel_profile", np.int64),  # FINITE_TIME or EXPONENTIAL
        ("initial_width", np.float64),  # F0 = P0, or rho0
        ("final_width", np.float64),  # F_Tf = P_Tf, or rho_inf
        ("settling_time", np.float64),  # Tf
        ("shape", np.float64),  # v
        ("decay_rate", np.float64),  # l2
        ("sigma", np.float64),
        ("breach_margin", np.float64),
        ("reset_on_breach", np.bool_),
        ("reset_fraction", np.float64),
        # the baselines: SMC (54), BSMC (56), PBC (57)
        ("smc_k", np.float64),
        ("smc_w", np.float64),
        ("smc_switch", np.float64),  # k'
        ("bsmc_k1", np.float64),
        ("bsmc_k2", np.float64),
        ("bsmc_k3", np.float64),
        ("bsmc_l1", np.float64),
        ("pbc_k4", np.float64),
        ("pbc_k5", np.float64),
        # the SMDO (9)-(20)
        ("observer_on", np.bool_),
        ("alpha1", np.float64),
        ("beta1", np.float64),
        ("exponent1", np.float64),  # p1 / q1
        ("reaching_gain", np.float64),  # m
        ("switching_gain", np.float64),  # n
        ("observer_max_step", np.float64),  # a longer dt is integrated in substeps (0: never)
    ],
    align=True,
)

# the state of one control stack: the funnel per axis, the SMDO, the torque of the last step
CONTROL_STATE = np.dtype(
    [
        # the branch of (25), fixed by the sign of the first error (1: e(0) >= 0; numba's nested
        # arrays in records cannot be boolean)
        ("upper_branch", np.uint8, (3,)),
        ("branch_set", np.bool_),
        ("funnel_origin", np.float64, (3,)),  # the funnel restarted at this time (reset policy)
        ("funnel_initial", np.float64, (3,)),  # ... from this width
        ("breaches", np.int64),
        ("observer_started", np.bool_),
        ("delta", np.float64, (3,)),  # the SMDO's states delta and s1
        ("s1", np.float64, (3,)),
        ("observer_error", np.float64, (3,)),  # e = delta - x2 of the last step
        ("observer_rate", np.float64, (3,)),  # x2 of the last step
        ("observer_surface", np.float64, (3,)),  # s (16)
        ("previous_torque", np.float64, (3,)),
        ("observer_resets", np.int64),  # the SMDO restarted: a step would have made it non-finite
    ],
    align=True,
)

# what one step gives
CONTROL_OUTPUT = np.dtype(
    [
        ("torque", np.float64, (3,)),
        ("disturbance_estimate", np.float64, (3,)),  # D_hat = Ip s1 (20)
        ("bound", np.float64, (3,)),  # the funnel's width (NaN for SMC and BSMC, or a held step)
        ("breached", np.uint8, (3,)),  # 1: the funnel clamped the error or restarted
        ("surface", np.float64, (3,)),
        ("epsilon", np.float64, (3,)),
    ],
    align=True,
)


@njit(cache=True, inline="always")
def _sig(x: float, a: float) -> float:
    power: float  # float ** float is Any to mypy (a negative base gives a complex)
    if x > 0:
        power = abs(x) ** a
        return power
    if x < 0:
        power = abs(x) ** a
        return -power
    return 0.0


@njit(cache=True, inline="always")
def _sign(x: float) -> float:
    return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)


@njit(cache=True)
def _performance(tau: float, f0: float, p: np.record) -> tuple[float, float, float]:
    """``F, dF/dt, d2F/dt2`` of (26), or ``rho`` of (57), at ``tau`` (time since the funnel's origin)."""
    if p.funnel_profile == EXPONENTIAL:
        return exponential_value(tau, f0, p.final_width, p.decay_rate)
    # p["shape"], not p.shape: to a type checker that is the scalar's own (empty) shape
    return finite_time_value(tau, f0, p.final_width, p.settling_time, p["shape"])


@njit(cache=True, inline="always")
def _row(m: FloatArray, i: int, v0: float, v1: float, v2: float) -> float:
    """Row ``i`` of ``m @ v`` (explicit sums: no BLAS call, no allocation)."""
    row: float = m[i, 0] * v0 + m[i, 1] * v1 + m[i, 2] * v2
    return row


@njit(cache=True, inline="always")
def _observer_finite(st: np.record) -> bool:
    for i in range(3):
        if not (
            math.isfinite(st.delta[i]) and math.isfinite(st.s1[i]) and math.isfinite(st.observer_error[i])
        ):
            return False
    return True


@njit(cache=True)
def _observer_restart(st: np.record, rate: FloatArray) -> None:
    """Restart the SMDO at this measurement, as at its first step (``D_hat = 0``): what a step that
    would have made its state non-finite does instead (counted in ``observer_resets``)."""
    for i in range(3):
        st.delta[i] = rate[i]
        st.observer_rate[i] = rate[i]
        st.s1[i] = 0.0
        st.observer_error[i] = 0.0
        st.observer_surface[i] = 0.0
    st.observer_resets += 1


@njit(cache=True, inline="always")
def _substeps(dt: float, max_step: float) -> int:
    """:func:`hil.core.observer.substeps`: one Euler step, unless ``dt`` is over ``max_step``."""
    if max_step <= 0.0 or not dt > max_step:
        return 1
    return max(1, math.ceil(dt / max_step - 1e-9))


@njit(cache=True, inline="always")
def _observer_euler(p: np.record, st: np.record, rate: FloatArray, dt: float) -> None:
    """One forward-Euler step of (16), (17), (19) over ``dt`` with the rate now and the torque held."""
    inertia = p.inertia
    a1, b1, e1x = p.alpha1, p.beta1, p.exponent1
    r0, r1, r2 = st.observer_rate[0], st.observer_rate[1], st.observer_rate[2]
    ip0, ip1, ip2 = (
        _row(inertia, 0, r0, r1, r2),
        _row(inertia, 1, r0, r1, r2),
        _row(inertia, 2, r0, r1, r2),
    )
    d0 = st.previous_torque[0] - (r1 * ip2 - r2 * ip1)
    d1 = st.previous_torque[1] - (r2 * ip0 - r0 * ip2)
    d2 = st.previous_torque[2] - (r0 * ip1 - r1 * ip0)
    for i in range(3):
        model = _row(p.inverse_inertia, i, d0, d1, d2)
        e_old = st.observer_error[i]
        st.delta[i] = st.delta[i] + dt * (model - a1 * e_old - b1 * _sig(e_old, e1x) + st.s1[i])  # (19)
        err = st.delta[i] - rate[i]
        err_rate = (err - e_old) / dt
        surface = a1 * err + err_rate + b1 * _sig(err, e1x)  # (16)
        st.observer_surface[i] = surface
        st.s1[i] = st.s1[i] + dt * (-p.reaching_gain * surface - p.switching_gain * _sign(surface))  # (17)
        st.observer_error[i] = err
        st.observer_rate[i] = rate[i]


@njit(cache=True, inline="always")
def _observer_update(p: np.record, st: np.record, rate: FloatArray, dt: float, estimate: FloatArray) -> None:
    """The SMDO (9)-(20) with the rate now and the torque of the last step; ``D_hat`` into ``estimate``.

    ``de/dt`` is the backward difference of ``e`` over the step (:mod:`hil.core.observer`). A step
    that would leave ``delta``, ``s1``, ``e`` or ``D_hat`` non-finite restarts the observer instead
    (:func:`_observer_restart`): its state is never non-finite."""
    inertia = p.inertia
    if not st.observer_started:
        for i in range(3):
            st.delta[i] = rate[i]
            st.observer_rate[i] = rate[i]
        st.observer_started = True
    else:
        n = _substeps(dt, p.observer_max_step)
        for _ in range(n):  # dt / 1 is dt, bit for bit
            _observer_euler(p, st, rate, dt / n)
            if not _observer_finite(st):
                _observer_restart(st, rate)
    s0, s1, s2 = st.s1[0], st.s1[1], st.s1[2]
    for i in range(3):
        estimate[i] = _row(inertia, i, s0, s1, s2)  # (20)
    if not (math.isfinite(estimate[0]) and math.isfinite(estimate[1]) and math.isfinite(estimate[2])):
        _observer_restart(st, rate)  # s1 finite but Ip s1 overflows
        for i in range(3):
            estimate[i] = 0.0


@njit(cache=True, inline="always")
def _baseline_inner(
    p: np.record,
    i: int,
    e: float,
    de: float,
    rate_i: float,
    ref_rate_i: float,
    ref_acc_i: float,
    out: np.record,
) -> None:
    """SMC (54) or BSMC (56) on axis ``i``: the bracket that :func:`_torque` multiplies by ``Ip``,
    into ``out.torque``."""
    if p.law == LAW_SMC:
        s2 = p.smc_w * e + de
        out.torque[i] = -p.smc_k * s2 - p.smc_switch * _sign(s2) - p.smc_w * de + ref_acc_i
        out.surface[i] = s2
    else:
        k1, l1 = p.bsmc_k1, p.bsmc_l1
        virtual_rate = -k1 * e + ref_rate_i
        s3 = l1 * e + (rate_i - virtual_rate)
        out.torque[i] = -p.bsmc_k2 * s3 - p.bsmc_k3 * _sign(s3) - (k1 + l1) * de + ref_acc_i - e
        out.surface[i] = s3
    out.bound[i] = math.nan
    out.epsilon[i] = 0.0


@njit(cache=True, inline="always")
def _funnel_inner(
    t: float,
    p: np.record,
    st: np.record,
    i: int,
    e: float,
    de: float,
    rate_i: float,
    ref_rate_i: float,
    ref_acc_i: float,
    out: np.record,
) -> None:
    """FPBSMC (53) or PBC (57) on axis ``i`` through the funnel (26) or (57) with its breach policy
    (SPEC 9) and the transformation (28)-(34); the bracket that :func:`_torque` multiplies by ``Ip``,
    into ``out.torque``."""
    sigma, margin = p.sigma, p.breach_margin
    f, df, d2f = _performance(t - st.funnel_origin[i], st.funnel_initial[i], p)
    upper = st.upper_branch[i] > 0
    lo = sigma if upper else 1.0
    hi = 1.0 if upper else sigma
    pad = margin * (lo + hi)
    normalised = e / f
    breach = normalised <= -lo + pad or normalised >= hi - pad
    if breach:
        st.breaches += 1
        if p.reset_on_breach:
            side = hi if normalised > 0 else lo
            width = abs(e) / (p.reset_fraction * side)
            st.funnel_initial[i] = max(width, 1.01 * p.final_width)
            st.funnel_origin[i] = t
            f, df, d2f = _performance(t - st.funnel_origin[i], st.funnel_initial[i], p)
            normalised = e / f
    clamped = min(max(normalised, -lo + pad), hi - pad)
    if clamped != normalised:
        breach = True
    out.breached[i] = 1 if breach else 0
    a = lo + clamped
    b = hi - clamped
    eps = math.log(a / lo) - math.log(b / hi)
    d_t = 1.0 / a + 1.0 / b
    d2_t = -1.0 / a**2 + 1.0 / b**2
    gamma = df / f
    kappa = d_t / f
    drift = de - e * gamma
    eps_rate = kappa * drift
    kappa_rate = d2_t * (drift / f) / f - kappa * gamma
    gamma_rate = d2f / f - gamma**2
    if p.law == LAW_PBC:  # (57) with E2
        k4 = p.pbc_k4
        virtual_rate = ref_rate_i + gamma * e - k4 * eps / kappa
        virtual_acceleration = (
            ref_acc_i + gamma_rate * e + gamma * de - k4 * ((de - e * gamma) - eps * kappa_rate / kappa**2)
        )
        rate_error = rate_i - virtual_rate
        out.torque[i] = virtual_acceleration - kappa * eps - p.pbc_k5 * rate_error
        out.surface[i] = 0.0
    else:  # FPBSMC (53)
        alpha2, c, beta2, exp2 = p.alpha2, p.c, p.beta2, p.exponent2
        surface = alpha2 * eps + (c * eps + eps_rate) + beta2 * _sig(eps, exp2)  # (39)
        sat = min(max(surface / p.boundary_layer, -1.0), 1.0)
        bracket = (
            -(alpha2 + c) * eps_rate
            - kappa_rate * de
            + kappa * ref_acc_i
            + kappa_rate * e * gamma
            + kappa * de * gamma
            + kappa * e * gamma_rate
            - beta2 * exp2 * abs(eps) ** (exp2 - 1.0) * eps_rate
            - p.lambda_ * surface
            - p.mu * sat
        )
        out.torque[i] = bracket / kappa
        out.surface[i] = surface
    out.bound[i] = f
    out.epsilon[i] = eps


@njit(cache=True, inline="always")
def _torque(p: np.record, st: np.record, rate: FloatArray, out: np.record) -> None:
    """``Ip inner + x2 x (Ip x2)``, the E1 compensation, finiteness, mask and limit, into ``out.torque``."""
    inertia = p.inertia
    w0, w1, w2 = rate[0], rate[1], rate[2]
    ip0, ip1, ip2 = _row(inertia, 0, w0, w1, w2), _row(inertia, 1, w0, w1, w2), _row(inertia, 2, w0, w1, w2)
    n0, n1, n2 = out.torque[0], out.torque[1], out.torque[2]
    torque0 = _row(inertia, 0, n0, n1, n2) + (w1 * ip2 - w2 * ip1)
    torque1 = _row(inertia, 1, n0, n1, n2) + (w2 * ip0 - w0 * ip2)
    torque2 = _row(inertia, 2, n0, n1, n2) + (w0 * ip1 - w1 * ip0)
    if p.observer_on:
        h0, h1, h2 = out.disturbance_estimate[0], out.disturbance_estimate[1], out.disturbance_estimate[2]
        if p.printed_compensation:
            torque0 -= _row(p.inverse_inertia, 0, h0, h1, h2)
            torque1 -= _row(p.inverse_inertia, 1, h0, h1, h2)
            torque2 -= _row(p.inverse_inertia, 2, h0, h1, h2)
        else:
            torque0 -= h0
            torque1 -= h1
            torque2 -= h2
    limit = p.torque_limit
    for i in range(3):
        value = torque0 if i == 0 else (torque1 if i == 1 else torque2)
        value = value if math.isfinite(value) else 0.0
        value = value * p.output_mask[i]
        if limit > 0:
            value = min(max(value, -limit), limit)
        out.torque[i] = value
        st.previous_torque[i] = value


@njit(cache=True)
def control_step(
    t: float,
    att: FloatArray,
    rate: FloatArray,
    ref_att: FloatArray,
    ref_rate: FloatArray,
    ref_acc: FloatArray,
    dt: float,
    p: np.record,
    st: np.record,
    out: np.record,
) -> bool:
    """One control step of the law ``p.law`` with parameters ``p``: the SMDO (9)-(20), the law
    (53), (54), (56) or (57), the E1 compensation, mask and limit; mutates the state ``st`` and
    writes the ``CONTROL_OUTPUT`` record ``out``. Returns False (nothing changed, ``out``
    untouched) for a non-finite measurement.

    Allocation-free: the batch simulator calls it once per member and step, where a 3-vector
    allocation costs as much as the arithmetic.
    """
    for i in range(3):
        if not (math.isfinite(att[i]) and math.isfinite(rate[i])):
            return False
    if p.observer_on:
        _observer_update(p, st, rate, dt, out.disturbance_estimate)
    else:
        for i in range(3):
            out.disturbance_estimate[i] = 0.0
    funnel = p.law == LAW_FPBSMC or p.law == LAW_PBC
    if funnel and not st.branch_set:
        for i in range(3):
            st.upper_branch[i] = 1 if att[i] - ref_att[i] >= 0.0 else 0
        st.branch_set = True
    # the law, axis by axis; out.torque holds ``inner`` (torque = Ip inner + x2 x (Ip x2))
    for i in range(3):
        e = att[i] - ref_att[i]
        de = rate[i] - ref_rate[i]
        out.breached[i] = 0
        if funnel:
            _funnel_inner(t, p, st, i, e, de, rate[i], ref_rate[i], ref_acc[i], out)
        else:
            _baseline_inner(p, i, e, de, rate[i], ref_rate[i], ref_acc[i], out)
    _torque(p, st, rate, out)
    return True


@njit(cache=True)
def hold_output(p: np.record, st: np.record, out: np.record) -> None:
    """The output of a step whose measurement was rejected: the last torque and ``D_hat`` held, no
    bound, no breach."""
    s0, s1, s2 = st.s1[0], st.s1[1], st.s1[2]
    for i in range(3):
        out.torque[i] = st.previous_torque[i]
        out.disturbance_estimate[i] = _row(p.inertia, i, s0, s1, s2) if p.observer_on else 0.0
        out.bound[i] = math.nan
        out.breached[i] = 0


@njit(cache=True)
def _stack_step(
    t: float,
    att: FloatArray,
    rate: FloatArray,
    ref_att: FloatArray,
    ref_rate: FloatArray,
    ref_acc: FloatArray,
    dt: float,
    params: RecordArray,
    state: RecordArray,
    output: RecordArray,
    rows: FloatArray,
) -> bool:
    """:func:`control_step` (or :func:`hold_output`) on a block's one-element records; the output
    record copied into the rows of ``rows`` (6, 3), in :data:`OUTPUT_ROWS` order (``breached`` as
    0 or 1)."""
    ok = control_step(t, att, rate, ref_att, ref_rate, ref_acc, dt, params[0], state[0], output[0])
    if not ok:
        hold_output(params[0], state[0], output[0])
    o = output[0]
    for i in range(3):
        rows[0, i] = o.torque[i]
        rows[1, i] = o.disturbance_estimate[i]
        rows[2, i] = o.bound[i]
        rows[3, i] = o.breached[i]
        rows[4, i] = o.epsilon[i]
        rows[5, i] = o.surface[i]
    return ok


OUTPUT_ROWS = ("torque", "disturbance_estimate", "bound", "breached", "epsilon", "surface")
"""The rows :func:`_stack_step` copies the ``CONTROL_OUTPUT`` record into, by field."""


def control_parameters(
    controller: str,
    gains: LawGains,
    observer_gains: ObserverGains | None,
    compensation: str = "corrected",
    torque_limit_Nm: float | None = None,
    inertia: np.ndarray | None = None,
    output_mask: np.ndarray | None = None,
    observer_max_step_s: float | None = None,
) -> np.ndarray:
    """The ``CONTROL_PARAMETERS`` record (one-element array) of one law (``gains``: that law's gains).

    ``observer_max_step_s``: the SMDO integrates a longer ``dt`` (a gap) in substeps no longer than
    this (:func:`hil.core.observer.substeps`); ``None``: every ``dt`` in one step."""
    if controller not in LAWS:
        raise ValueError(f"unknown controller {controller!r}; choose from {sorted(LAWS)}")
    rec = np.zeros(1, CONTROL_PARAMETERS)
    p = rec[0]
    p["law"] = LAWS[controller]
    inertia = np.eye(3) if inertia is None else np.asarray(inertia, dtype=float)
    p["inertia"], p["inverse_inertia"] = inertia, np.linalg.inv(inertia)
    p["output_mask"] = np.ones(3) if output_mask is None else np.asarray(output_mask, float)
    g = gains  # the gains of the law named (a scenario's gains.<controller>)
    if controller == "fpbsmc":
        assert isinstance(g, FpbsmcGains)
        p["c"], p["alpha2"], p["beta2"], p["exponent2"] = g.c, g.alpha2, g.beta2, g.p2 / g.q2
        p["lambda_"], p["mu"], p["boundary_layer"] = g.lambda_, g.mu, g.boundary_layer
        p["funnel_profile"] = FINITE_TIME
        p["initial_width"], p["final_width"], p["settling_time"], p["shape"] = g.P0, g.P_Tf, g.Tf, g.v
    elif controller == "pbc":
        assert isinstance(g, PbcGains)
        p["funnel_profile"] = EXPONENTIAL
        p["initial_width"], p["final_width"], p["decay_rate"] = g.rho0, g.rho_inf, g.l2
        p["pbc_k4"], p["pbc_k5"] = g.k4, g.k5
    elif controller == "smc":
        assert isinstance(g, SmcGains)
        p["smc_k"], p["smc_w"], p["smc_switch"] = g.k, g.w, g.k_switch
    else:
        assert isinstance(g, BsmcGains)
        p["bsmc_k1"], p["bsmc_k2"], p["bsmc_k3"], p["bsmc_l1"] = g.k1, g.k2, g.k3, g.l1
    if controller in ("fpbsmc", "pbc"):
        assert isinstance(g, FpbsmcGains | PbcGains)
        p["sigma"], p["breach_margin"] = g.sigma, g.breach_margin
        p["reset_on_breach"] = g.breach_policy == "reset"
        p["reset_fraction"] = 0.5
    o = observer_gains or ObserverGains()
    p["alpha1"], p["beta1"], p["exponent1"] = o.alpha1, o.beta1, o.p1 / o.q1
    p["reaching_gain"], p["switching_gain"] = o.m, o.n
    p["observer_max_step"] = observer_max_step_s or 0.0
    p["observer_on"] = observer_gains is not None
    p["printed_compensation"] = compensation == "printed"
    p["torque_limit"] = torque_limit_Nm or 0.0
    return rec


def initial_control_state(params: np.ndarray) -> np.ndarray:
    """The ``CONTROL_STATE`` (one-element array) after a reset: the funnel at its initial width."""
    state = np.zeros(1, CONTROL_STATE)
    state["funnel_initial"] = params["initial_width"][0]
    return state


class _LawView:
    """What callers read from ``stack.law``: its name, gains and the controller's ``Ip``."""

    def __init__(self, name: str, gains: LawGains, inertia: np.ndarray) -> None:
        self.name = name
        self.gains = gains
        self.inertia = inertia


class _ObserverView:
    def __init__(self, stack: CompiledStack) -> None:
        self._stack = stack
        self.gains = stack.observer_gains

    @property
    def estimate(self) -> np.ndarray:
        s1: FloatArray = self._stack.state[0]["s1"]
        return self._stack.law.inertia @ s1

    @property
    def resets(self) -> int:
        """How often the SMDO was restarted since the stack's last reset (its state would have
        gone non-finite)."""
        return int(self._stack._resets[0])


class CompiledStack:
    """A law + optional SMDO + compensation + mask + limit, compiled; drop-in for ControlStack.

    Its parameters, state and output are the records ``CONTROL_PARAMETERS``, ``CONTROL_STATE`` and
    ``CONTROL_OUTPUT`` of :func:`control_step` (one-element arrays)."""

    def __init__(
        self,
        controller: str,
        gains: LawGains,
        inertia: np.ndarray,
        observer_gains: ObserverGains | None,
        compensation: str = "corrected",
        torque_limit_Nm: float | None = None,
        output_mask: np.ndarray | None = None,
        observer_max_step_s: float | None = None,
    ) -> None:
        inertia = np.ascontiguousarray(inertia, dtype=float)
        self.law = _LawView(controller, gains, inertia)
        self.observer_gains = observer_gains
        self.observer = _ObserverView(self) if observer_gains is not None else None
        self.compensation = compensation
        self.torque_limit = torque_limit_Nm
        self.params = control_parameters(
            controller, gains, observer_gains, compensation, torque_limit_Nm, inertia, output_mask,
            observer_max_step_s,
        )  # fmt: skip
        self.inverse = self.params["inverse_inertia"][0]
        self.mask = self.params["output_mask"][0]
        self._out = np.zeros(1, CONTROL_OUTPUT)
        self._funnel = controller in ("fpbsmc", "pbc")
        self.state = initial_control_state(self.params)
        self._resets = self.state["observer_resets"]  # a view: the state is reset in place
        self.rejected_measurements = 0

    def reset(self) -> None:
        """Back to the state after construction, in place (views of the state stay valid)."""
        self.state[...] = initial_control_state(self.params)
        self.rejected_measurements = 0

    @property
    def breach_count(self) -> int:
        return int(self.state[0]["breaches"])

    def step(
        self, t: float, measurement: Measurement, reference: ReferenceSample, dt: float
    ) -> ControlOutput:
        """One step; the output's arrays are new each step (rows of one new array), never the
        stack's own."""
        rows = np.empty((6, 3))
        ok = _stack_step(
            float(t),
            np.asarray(measurement.attitude, float),
            np.asarray(measurement.attitude_rate, float),
            np.asarray(reference.attitude, float),
            np.asarray(reference.rate, float),
            np.asarray(reference.acceleration, float),
            float(dt),
            self.params,
            self.state,
            self._out,
            rows,
        )
        torque, estimate, bound, breached, epsilon, surface = rows
        if not ok:
            self.rejected_measurements += 1
            return ControlOutput(torque, estimate, diagnostics={"rejected": np.ones(1)})
        if not self._funnel:
            return ControlOutput(torque, estimate, diagnostics={"epsilon": epsilon, "surface": surface})
        return ControlOutput(
            torque, estimate, bound, breached > 0, diagnostics={"epsilon": epsilon, "surface": surface}
        )
