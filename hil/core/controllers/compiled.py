"""The control stacks as one compiled step (numba): every law, the SMDO, the funnel, compensation.

Laws: FPBSMC (53) on the funnel of ``F(t)`` (26)-(34), and the baselines SMC (54), BSMC (56) and
PBC (57, on the funnel of ``rho(t)``), each with the optional SMDO (9)-(20) and the E1
compensation. The reference implementation is the Python one:
:class:`~hil.core.controllers.base.ControlStack` with the law classes, the
:class:`~hil.core.performance.Funnel` and the :class:`~hil.core.observer.SlidingModeDisturbanceObserver`.
This module computes the same step, operation for operation, in a single compiled call: the
Python stack spends about 130 us per step in numpy calls on 3-vectors, too much for a controller
that must answer within the plant's 1 ms step on a shared 2-core machine (measured on this
machine; ``bench/bench_realtime.py`` reports the compiled step's ``controller_compute_us``).
``tests/test_compiled_controller.py`` holds the two equal over whole runs of every IV-B2
scenario. The batch simulator (:mod:`hil.sim.batch`) calls
:func:`control_step` for every member of a batch.

:class:`CompiledFpbsmcStack` has the interface of ``ControlStack`` (``step``, ``reset``,
``law.inertia``, ``rejected_measurements``, ``observer``), so it drops in wherever a control stack
is used.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from hil.core.controllers.base import ControlOutput
from hil.core.controllers.fpbsmc import FpbsmcGains
from hil.core.observer import ObserverGains
from hil.core.performance import _R_FLOOR

# parameter vector
(G_C, G_ALPHA2, G_BETA2, G_EXP2, G_LAMBDA, G_MU, G_P0, G_PTF, G_TF, G_V, G_SIGMA, G_PHI,
 G_MARGIN, G_RESET, G_RESET_FRACTION, O_ALPHA1, O_BETA1, O_EXP1, O_M, O_N, O_ON, C_PRINTED,
 C_LIMIT) = range(23)  # fmt: skip
# the law and its baseline gains; the funnel profile (G_P0, G_PTF, G_TF, G_V above: F0, F_Tf, Tf, v
# of (26), or rho0, rho_inf, l2 of the PBC's rho(t) with F_KIND = 1)
L_KIND, F_KIND, SMC_K, SMC_W, SMC_KS, B_K1, B_K2, B_K3, B_L1, P_K4, P_K5 = range(23, 34)
N_PARAMS = 34
LAW_FPBSMC, LAW_SMC, LAW_BSMC, LAW_PBC = 0, 1, 2, 3
LAWS = {"fpbsmc": LAW_FPBSMC, "smc": LAW_SMC, "bsmc": LAW_BSMC, "pbc": LAW_PBC}

# state vector
S_BRANCH = 0  # 0:3 upper branch (1.0 / 0.0)
S_BRANCH_SET = 3
S_ORIGIN = 4  # 4:7
S_INITIAL = 7  # 7:10 current funnel F0 per axis
S_BREACHES = 10
S_DELTA = 11  # 11:14
S_S1 = 14  # 14:17
S_ERR = 17  # 17:20
S_RATE = 20  # 20:23
S_OBS_SET = 23
S_SURF = 24  # 24:27 observer surface
S_PREV = 27  # 27:30 previous torque
N_STATE = 30


@njit(cache=True, inline="always")
def _sig(x, a):
    if x > 0:
        return abs(x) ** a
    if x < 0:
        return -(abs(x) ** a)
    return 0.0


@njit(cache=True, inline="always")
def _sign(x):
    return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)


@njit(cache=True)
def _performance(tau, f0, p):
    """``F, dF/dt, d2F/dt2`` of (26), or ``rho`` of (57), at ``tau`` (time since the funnel's origin)."""
    if p[F_KIND] > 0:
        decay = (f0 - p[G_PTF]) * math.exp(-p[G_TF] * tau)
        return decay + p[G_PTF], -p[G_TF] * decay, p[G_TF] ** 2 * decay
    k = 1.0 / (1.0 - p[G_V])
    tf = p[G_TF]
    span = f0 - p[G_PTF]
    r = min(max((tf - tau) / tf, _R_FLOOR), 1.0)
    if tau < tf:
        return (
            r**k * span + p[G_PTF],
            -(k / tf) * r ** (k - 1.0) * span,
            (k * (k - 1.0) / tf**2) * r ** (k - 2.0) * span,
        )
    return p[G_PTF], 0.0, 0.0


@njit(cache=True, inline="always")
def _row(m, i, v0, v1, v2):
    """Row ``i`` of ``m @ v`` (explicit sums: no BLAS call, no allocation)."""
    return m[i, 0] * v0 + m[i, 1] * v1 + m[i, 2] * v2


@njit(cache=True)
def control_step(t, att, rate, ref_att, ref_rate, ref_acc, dt, p, inertia, inverse, mask, st, out):
    """One control step of the law ``p[L_KIND]``; mutates ``st``; writes ``out`` rows: torque,
    D_hat, funnel width (NaN for SMC and BSMC), breached, surface, epsilon. Returns False (nothing
    changed) for a non-finite measurement.

    Allocation-free (scalars and the rows of ``out``): the batch simulator calls it once per member
    and step, where a 3-vector allocation costs as much as the arithmetic.
    """
    for i in range(3):
        if not (math.isfinite(att[i]) and math.isfinite(rate[i])):
            return False
    # --- SMDO (9)-(20): update with the rate now and the torque of the last step ---------------
    if p[O_ON] > 0:
        if st[S_OBS_SET] == 0.0:
            for i in range(3):
                st[S_DELTA + i] = rate[i]
                st[S_RATE + i] = rate[i]
            st[S_OBS_SET] = 1.0
        else:
            a1, b1, e1x = p[O_ALPHA1], p[O_BETA1], p[O_EXP1]
            r0, r1, r2 = st[S_RATE], st[S_RATE + 1], st[S_RATE + 2]
            ip0, ip1, ip2 = (
                _row(inertia, 0, r0, r1, r2),
                _row(inertia, 1, r0, r1, r2),
                _row(inertia, 2, r0, r1, r2),
            )
            d0 = st[S_PREV] - (r1 * ip2 - r2 * ip1)
            d1 = st[S_PREV + 1] - (r2 * ip0 - r0 * ip2)
            d2 = st[S_PREV + 2] - (r0 * ip1 - r1 * ip0)
            for i in range(3):
                model = _row(inverse, i, d0, d1, d2)
                e_old = st[S_ERR + i]
                st[S_DELTA + i] = st[S_DELTA + i] + dt * (
                    model - a1 * e_old - b1 * _sig(e_old, e1x) + st[S_S1 + i]
                )
                err = st[S_DELTA + i] - rate[i]
                err_rate = (err - e_old) / dt
                surface = a1 * err + err_rate + b1 * _sig(err, e1x)
                st[S_SURF + i] = surface
                st[S_S1 + i] = st[S_S1 + i] + dt * (-p[O_M] * surface - p[O_N] * _sign(surface))
                st[S_ERR + i] = err
                st[S_RATE + i] = rate[i]
        s0, s1, s2 = st[S_S1], st[S_S1 + 1], st[S_S1 + 2]
        for i in range(3):
            out[1, i] = _row(inertia, i, s0, s1, s2)
    else:
        for i in range(3):
            out[1, i] = 0.0
    # --- the law, axis by axis; out[0] holds ``inner`` (torque = Ip inner + x2 x (Ip x2)) --------
    law = int(p[L_KIND])
    if law == LAW_FPBSMC or law == LAW_PBC:
        if st[S_BRANCH_SET] == 0.0:
            for i in range(3):
                st[S_BRANCH + i] = 1.0 if att[i] - ref_att[i] >= 0.0 else 0.0
            st[S_BRANCH_SET] = 1.0
    sigma, margin = p[G_SIGMA], p[G_MARGIN]
    c, alpha2, beta2, exp2 = p[G_C], p[G_ALPHA2], p[G_BETA2], p[G_EXP2]
    for i in range(3):
        e = att[i] - ref_att[i]
        de = rate[i] - ref_rate[i]
        out[3, i] = 0.0
        if law == LAW_SMC:  # (54)
            s2 = p[SMC_W] * e + de
            out[0, i] = -p[SMC_K] * s2 - p[SMC_KS] * _sign(s2) - p[SMC_W] * de + ref_acc[i]
            out[2, i] = math.nan
            out[4, i] = s2
            out[5, i] = 0.0
            continue
        if law == LAW_BSMC:  # (56)
            k1, l1 = p[B_K1], p[B_L1]
            virtual_rate = -k1 * e + ref_rate[i]
            s3 = l1 * e + (rate[i] - virtual_rate)
            out[0, i] = -p[B_K2] * s3 - p[B_K3] * _sign(s3) - (k1 + l1) * de + ref_acc[i] - e
            out[2, i] = math.nan
            out[4, i] = s3
            out[5, i] = 0.0
            continue
        # --- funnel (26) or (57) with the breach policy, transformation (28)-(34) --------------
        f, df, d2f = _performance(t - st[S_ORIGIN + i], st[S_INITIAL + i], p)
        upper = st[S_BRANCH + i] > 0.5
        lo = sigma if upper else 1.0
        hi = 1.0 if upper else sigma
        pad = margin * (lo + hi)
        normalised = e / f
        breach = normalised <= -lo + pad or normalised >= hi - pad
        if breach:
            st[S_BREACHES] += 1.0
            if p[G_RESET] > 0:
                side = hi if normalised > 0 else lo
                width = abs(e) / (p[G_RESET_FRACTION] * side)
                st[S_INITIAL + i] = max(width, 1.01 * p[G_PTF])
                st[S_ORIGIN + i] = t
                f, df, d2f = _performance(t - st[S_ORIGIN + i], st[S_INITIAL + i], p)
                normalised = e / f
        clamped = min(max(normalised, -lo + pad), hi - pad)
        if clamped != normalised:
            breach = True
        out[3, i] = 1.0 if breach else 0.0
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
        if law == LAW_PBC:  # (57) with E2
            k4 = p[P_K4]
            virtual_rate = ref_rate[i] + gamma * e - k4 * eps / kappa
            virtual_acceleration = (
                ref_acc[i]
                + gamma_rate * e
                + gamma * de
                - k4 * ((de - e * gamma) - eps * kappa_rate / kappa**2)
            )
            rate_error = rate[i] - virtual_rate
            out[0, i] = virtual_acceleration - kappa * eps - p[P_K5] * rate_error
            out[4, i] = 0.0
        else:  # FPBSMC (53)
            surface = alpha2 * eps + (c * eps + eps_rate) + beta2 * _sig(eps, exp2)
            sat = min(max(surface / p[G_PHI], -1.0), 1.0)
            bracket = (
                -(alpha2 + c) * eps_rate
                - kappa_rate * de
                + kappa * ref_acc[i]
                + kappa_rate * e * gamma
                + kappa * de * gamma
                + kappa * e * gamma_rate
                - beta2 * exp2 * abs(eps) ** (exp2 - 1.0) * eps_rate
                - p[G_LAMBDA] * surface
                - p[G_MU] * sat
            )
            out[0, i] = bracket / kappa
            out[4, i] = surface
        out[2, i] = f
        out[5, i] = eps
    # --- torque, compensation (E1), finiteness, mask, limit ------------------------------------
    w0, w1, w2 = rate[0], rate[1], rate[2]
    ip0, ip1, ip2 = _row(inertia, 0, w0, w1, w2), _row(inertia, 1, w0, w1, w2), _row(inertia, 2, w0, w1, w2)
    n0, n1, n2 = out[0, 0], out[0, 1], out[0, 2]
    torque0 = _row(inertia, 0, n0, n1, n2) + (w1 * ip2 - w2 * ip1)
    torque1 = _row(inertia, 1, n0, n1, n2) + (w2 * ip0 - w0 * ip2)
    torque2 = _row(inertia, 2, n0, n1, n2) + (w0 * ip1 - w1 * ip0)
    if p[O_ON] > 0:
        h0, h1, h2 = out[1, 0], out[1, 1], out[1, 2]
        if p[C_PRINTED] > 0:
            torque0 -= _row(inverse, 0, h0, h1, h2)
            torque1 -= _row(inverse, 1, h0, h1, h2)
            torque2 -= _row(inverse, 2, h0, h1, h2)
        else:
            torque0 -= h0
            torque1 -= h1
            torque2 -= h2
    limit = p[C_LIMIT]
    for i in range(3):
        value = torque0 if i == 0 else (torque1 if i == 1 else torque2)
        value = value if math.isfinite(value) else 0.0
        value = value * mask[i]
        if limit > 0:
            value = min(max(value, -limit), limit)
        out[0, i] = value
        st[S_PREV + i] = value
    return True


def control_parameters(
    controller: str,
    gains,
    observer_gains: ObserverGains | None,
    compensation: str = "corrected",
    torque_limit_Nm: float | None = None,
) -> np.ndarray:
    """The parameter vector of :func:`control_step` for one law (``gains``: that law's gains)."""
    if controller not in LAWS:
        raise ValueError(f"unknown controller {controller!r}; choose from {sorted(LAWS)}")
    p = np.zeros(N_PARAMS)
    p[L_KIND] = LAWS[controller]
    g = gains
    if controller == "fpbsmc":
        p[[G_C, G_ALPHA2, G_BETA2, G_LAMBDA, G_MU, G_P0, G_PTF, G_TF, G_V, G_PHI]] = [
            g.c, g.alpha2, g.beta2, g.lambda_, g.mu, g.P0, g.P_Tf, g.Tf, g.v, g.boundary_layer,
        ]  # fmt: skip
        p[G_EXP2] = g.p2 / g.q2
    elif controller == "pbc":
        p[F_KIND] = 1.0
        p[[G_P0, G_PTF, G_TF, P_K4, P_K5]] = [g.rho0, g.rho_inf, g.l2, g.k4, g.k5]
    elif controller == "smc":
        p[[SMC_K, SMC_W, SMC_KS]] = [g.k, g.w, g.k_switch]
    else:
        p[[B_K1, B_K2, B_K3, B_L1]] = [g.k1, g.k2, g.k3, g.l1]
    if controller in ("fpbsmc", "pbc"):
        p[[G_SIGMA, G_MARGIN]] = [g.sigma, g.breach_margin]
        p[G_RESET] = 1.0 if g.breach_policy == "reset" else 0.0
        p[G_RESET_FRACTION] = 0.5
    o = observer_gains or ObserverGains()
    p[[O_ALPHA1, O_BETA1, O_M, O_N]] = [o.alpha1, o.beta1, o.m, o.n]
    p[O_EXP1] = o.p1 / o.q1
    p[O_ON] = 1.0 if observer_gains is not None else 0.0
    p[C_PRINTED] = 1.0 if compensation == "printed" else 0.0
    p[C_LIMIT] = torque_limit_Nm or 0.0
    return p


def initial_control_state(p: np.ndarray) -> np.ndarray:
    """The state of :func:`control_step` after a reset: the funnel at its initial width."""
    state = np.zeros(N_STATE)
    state[S_INITIAL : S_INITIAL + 3] = p[G_P0]
    return state


class _LawView:
    """What callers read from ``stack.law``: its name, gains and the controller's ``Ip``."""

    def __init__(self, name: str, gains, inertia: np.ndarray) -> None:
        self.name = name
        self.gains = gains
        self.inertia = inertia


class _ObserverView:
    def __init__(self, stack: CompiledStack) -> None:
        self._stack = stack
        self.gains = stack.observer_gains

    @property
    def estimate(self) -> np.ndarray:
        return self._stack.law.inertia @ self._stack.state[S_S1 : S_S1 + 3]


class CompiledStack:
    """A law + optional SMDO + compensation + mask + limit, compiled; drop-in for ControlStack."""

    def __init__(
        self,
        controller: str,
        gains,
        inertia: np.ndarray,
        observer_gains: ObserverGains | None,
        compensation: str = "corrected",
        torque_limit_Nm: float | None = None,
        output_mask: np.ndarray | None = None,
    ) -> None:
        inertia = np.ascontiguousarray(inertia, dtype=float)
        self.law = _LawView(controller, gains, inertia)
        self.inverse = np.linalg.inv(inertia)
        self.observer_gains = observer_gains
        self.observer = _ObserverView(self) if observer_gains is not None else None
        self.compensation = compensation
        self.torque_limit = torque_limit_Nm
        self.mask = np.ones(3) if output_mask is None else np.asarray(output_mask, float)
        self.params = control_parameters(controller, gains, observer_gains, compensation, torque_limit_Nm)
        self._out = np.zeros((6, 3))
        self.reset()

    def reset(self) -> None:
        self.state = initial_control_state(self.params)
        self.rejected_measurements = 0

    @property
    def breach_count(self) -> int:
        return int(self.state[S_BREACHES])

    def step(self, t: float, measurement, reference, dt: float) -> ControlOutput:
        out = self._out
        ok = control_step(
            float(t),
            np.asarray(measurement.attitude, float),
            np.asarray(measurement.attitude_rate, float),
            np.asarray(reference.attitude, float),
            np.asarray(reference.rate, float),
            np.asarray(reference.acceleration, float),
            float(dt),
            self.params,
            self.law.inertia,
            self.inverse,
            self.mask,
            self.state,
            out,
        )
        if not ok:
            self.rejected_measurements += 1
            held = self.observer.estimate if self.observer is not None else np.zeros(3)
            return ControlOutput(
                self.state[S_PREV : S_PREV + 3].copy(), held, diagnostics={"rejected": np.ones(1)}
            )
        funnel = self.params[L_KIND] in (LAW_FPBSMC, LAW_PBC)
        return ControlOutput(
            torque=out[0].copy(),
            disturbance_estimate=out[1].copy(),
            bound=out[2].copy() if funnel else None,
            breached=out[3] > 0.5 if funnel else None,
            diagnostics={"epsilon": out[5].copy(), "surface": out[4].copy()},
        )


class CompiledFpbsmcStack(CompiledStack):
    """FPBSMC + optional SMDO, compiled (the real-time controller's default)."""

    def __init__(
        self,
        gains: FpbsmcGains,
        inertia: np.ndarray,
        observer_gains: ObserverGains | None,
        compensation: str = "corrected",
        torque_limit_Nm: float | None = None,
        output_mask: np.ndarray | None = None,
    ) -> None:
        super().__init__("fpbsmc", gains, inertia, observer_gains, compensation, torque_limit_Nm, output_mask)
