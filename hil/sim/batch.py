"""Vectorised batch simulator: N closed-loop runs stepped at once, arrays with a leading batch axis.

Every member is one case: a scenario (plant, reference, faults, noise seed, gains, the controller's
``Ip``), a controller, the SMDO on or off, and a netem command link. Each member
computes exactly the closed loop of :mod:`hil.sim.simulator` (same order of operations per step):

1. measurement of the plant (second-order (3) or 9-DOF (1));
2. reference ``x1d`` and derivatives (Han's TD step, sinusoid or chirp, SPEC 7);
3. the compiled control step (:func:`hil.core.controllers.compiled.control_step`: SMDO (9)-(20),
   the law (53), (54), (56) or (57), E1 compensation, mask, limit);
4. the command link of :class:`hil.sim.link.DelayedLink` (the netem draws of any spec, arrival in
   whole steps, the newest arrived command applied); the BLDC servos of
   :class:`hil.core.bldc.ServoActuator` when the scenario has ``[servo]`` (the same compiled
   :func:`hil.core.bldc.servo_period`); then the fault model (6) with its pipeline delay (not with
   ``fault_source = "physical"``, as in ``ServoActuator``);
5. ``tau_d`` (band-limited white noise, seeded as :class:`hil.core.disturbances.WhiteNoiseTorque`);
6. one RK4 step of the plant under ``tau_c + tau_d``.

The state of all members lives in arrays ``(N, ...)``; one compiled call advances every member over
a chunk of steps (members outer, steps inner: each member's state stays in cache). Open-loop
random draws (noise, link delays and losses) are made per chunk from the same generators the
scalar blocks use, so member ``i`` equals the scalar run of case ``i`` (``tests/test_batch.py``:
to 1e-9).

The metrics of :func:`hil.sim.metrics.compute_metrics` are accumulated while stepping (no per-step
arrays), and per-step traces are kept only when asked (``record=True``).
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, replace

import numpy as np
from numba import njit

from hil.config.scenario import ChirpConfig, Scenario, SinusoidConfig, StepReference, build_plant, build_run
from hil.core.bldc import pack, servo_period
from hil.core.controllers.compiled import (
    L_KIND,
    LAW_FPBSMC,
    LAW_PBC,
    N_PARAMS,
    N_STATE,
    O_ON,
    S_PREV,
    S_S1,
    control_parameters,
    control_step,
    initial_control_state,
)
from hil.core.netem import Impairment, NetemSpec, parse
from hil.core.plants import nine_dof_kernel as kernel
from hil.core.plants.second_order import SecondOrderPlant
from hil.core.plants.second_order import rk4_step as second_order_step
from hil.core.references import chirp, fhan, sinusoid
from hil.sim.link import COMMAND_DATAGRAM, DelayedLink, command_link_text
from hil.sim.simulator import SimulationResult, model_mismatch_disturbance, simulate_blocks

# --- a case ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BatchCase:
    """One run: a scenario (already carrying its seed, faults and controller ``Ip`` scale), a
    controller, the SMDO on or off, and the command link: netem delay and uniform jitter (ms),
    plus any other netem options in ``netem`` (``"loss 5% 25%"``, ``"duplicate 1% reorder 10%"``,
    or a delay of its own, ``"delay 5ms 2ms distribution normal"``, when ``delay_ms`` and
    ``jitter_ms`` are 0). The link's draws are seeded by ``link_seed`` (default: the scenario's)."""

    scenario: Scenario
    controller: str
    observer: bool
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    link_seed: int | None = None  # the link's draws; None: the scenario's seed
    netem: str = ""

    def __post_init__(self) -> None:
        command_link_text(self.delay_ms, self.jitter_ms, self.netem)  # refused here, not mid-batch

    @property
    def link_rng_seed(self) -> int:
        return self.scenario.scenario.seed if self.link_seed is None else self.link_seed

    @property
    def link_text(self) -> str:
        return command_link_text(self.delay_ms, self.jitter_ms, self.netem)


def scalar_blocks(case: BatchCase):
    """The blocks of the scalar simulator for ``case`` (the command link only when it impairs)."""
    blocks = build_run(case.scenario, case.controller, case.observer)
    if case.link_text:
        link = Impairment(parse(case.link_text), case.link_rng_seed)
        blocks = replace(blocks, actuator=DelayedLink(blocks.actuator, link, case.scenario.scenario.step_s))
    return blocks


def simulate_case(case: BatchCase) -> SimulationResult:
    """The scalar in-process run of ``case`` (what each batch member must equal)."""
    sc = case.scenario
    return simulate_blocks(scalar_blocks(case), sc.steps, sc.scenario.step_s, sc.scenario.name)


# --- per-member parameter layouts --------------------------------------------------------------

REF_TD, REF_SINE, REF_CHIRP = 0, 1, 2
# reference parameters: TD (final, h, speed, filter_factor, start); sine (a, w, phase, offset);
# chirp (a0, a1, w0, w1, sweep)
N_REF = 5
# reference state: v1, v2, k
# fault segment columns
SEG_START, SEG_EFF, SEG_AMP, SEG_FREQ, SEG_PHASE, SEG_OFFSET = range(6)

# metric configuration per member
(MC_TF, MC_BAND, MC_ONSET, MC_WINDOW_START, MC_P0, MC_PTF, MC_V, MC_SIGMA, MC_OBSERVER) = range(9)
N_MC = 9
# metric accumulators per member
(M_PEAK, M_PEAK_ONSET, M_PEAK_TF, M_SQ_TF, M_N_TF, M_FINAL, M_LAST_UNSETTLED, M_OUTSIDE,
 M_OUTSIDE_TF, M_BREACH, M_PEAK_TORQUE, M_NONFINITE, M_RES_SQ, M_D_SQ, M_FAULT_SQ, M_FAULTRES_SQ,
 M_N_D, M_BRANCH_SET) = range(18)  # fmt: skip
M_BRANCH = 18  # 18:21 the prescribed bound's branch per axis (sign of the first error)
N_M = 21

# 9-DOF lumped-disturbance lag (central differences need the next rate): per member
# prev rate (k-1), prev2 rate (k-2), and for step k-1: command, D_hat, tau_d
LAG_R1, LAG_R2, LAG_CMD, LAG_DHAT, LAG_TAUD = 0, 3, 6, 9, 12
N_LAG = 15

# trace channels (record=True), each (N, steps, 3)
TRACES = (
    "attitude rate reference reference_rate commanded_torque delivered_torque disturbance_torque "
    "disturbance_estimate efficiency bias breached"
).split()
(T_ATT, T_RATE, T_REF, T_REF_RATE, T_CMD, T_DEL, T_TAUD, T_DHAT, T_EFF, T_BIAS, T_BREACHED) = range(11)


# --- compiled pieces ---------------------------------------------------------------------------


@njit(cache=True)
def _reference(kind, rp, rs, t, out):
    """Write ``x1d, dx1d, d2x1d`` (unmasked scalars) into ``out``; advance the TD state ``rs``."""
    if kind == REF_TD:
        final, h, speed, ff, start = rp[0], rp[1], rp[2], rp[3], rp[4]
        while (rs[2] + 0.5) * h <= t:
            t_k = rs[2] * h
            target = final if t_k >= start else 0.0
            f = fhan(rs[0] - target, rs[1], speed, ff)
            v1 = rs[0] + h * rs[1]
            v2 = rs[1] + h * f
            rs[0] = v1
            rs[1] = v2
            rs[2] += 1.0
        target = final if t >= start else 0.0
        out[0] = rs[0]
        out[1] = rs[1]
        out[2] = fhan(rs[0] - target, rs[1], speed, ff)
    elif kind == REF_SINE:
        out[0], out[1], out[2] = sinusoid(rp[0], rp[1], rp[2], rp[3], t)
    else:
        out[0], out[1], out[2] = chirp(rp[0], rp[1], rp[2], rp[3], rp[4], t)


@njit(cache=True)
def _bound_value(t, p0, ptf, tf, v):
    """``F(t)`` of (26) without resets: the prescribed bound the metrics judge every law against."""
    if t < tf:
        k = 1.0 / (1.0 - v)
        r = min(max((tf - t) / tf, 1e-9), 1.0)
        return r**k * (p0 - ptf) + ptf
    return ptf


@njit(cache=True)
def _lumped_metrics(m, acc, mc, mask, rate, cmd, dhat, taud, inertia):
    """Accumulate the D-estimate sums for one step with ``dw/dt = acc`` (9-DOF plant)."""
    ip_rate = kernel._mv(inertia, rate)
    gyro = kernel._cross(rate[0], rate[1], rate[2], ip_rate[0], ip_rate[1], ip_rate[2])
    ia = kernel._mv(inertia, acc)
    for i in range(3):
        if mask[i] > 0:
            d = ia[i] + gyro[i] - cmd[i]
            fault = d - taud[i]
            m[M_RES_SQ] += (dhat[i] - d) ** 2
            m[M_D_SQ] += d * d
            m[M_FAULT_SQ] += fault * fault
            m[M_FAULTRES_SQ] += (dhat[i] - fault) ** 2
            m[M_N_D] += 1.0


@njit(cache=True)
def _advance(
    k0, k1, steps, dt, plant_kind,
    x, plant_time, so_inertia, so_inverse, nd_brakes, nd_sc, nd_coef, nd_ib, nd_jp, nd_if, nd_rb, nd_rp,
    nd_pp, nd_pr, nd_pb,
    cp, c_inertia, c_inverse, c_mask, cst,
    ref_kind, ref_p, ref_mask, ref_state,
    segs, n_segs, fault_mask, pipe, pipe_len,
    link_cmd, link_arrival, link_applied, link_applied_step, arrivals,
    servo_on, servo_kind, servo_p, servo_ks, servo_travel, servo_substeps, servo_res, servo_field,
    servo_physical, servo_state,
    tau_d,
    mc, metric_mask, mets, lag,
    record, traces, bounds,
):  # fmt: skip
    """Advance every member from step ``k0`` to ``k1`` (exclusive). ``arrivals`` and ``tau_d`` hold
    the chunk's link arrival steps and disturbance torques, ``(N, k1 - k0[, 3])``."""
    n = x.shape[0]
    out = np.zeros((6, 3))
    ref = np.zeros(3)
    att = np.empty(3)
    rate = np.empty(3)
    ra = np.empty(3)
    rr = np.empty(3)
    racc = np.empty(3)
    tau = np.empty(3)
    eff = np.empty(3)
    bias = np.empty(3)
    delivered = np.empty(3)
    rk = np.empty((4, 6))
    xs = np.empty(6)
    servo_out = np.empty(3)
    servo_log = np.zeros(2)
    nd_m3, nd_a, nd_v = np.empty((kernel.N_M3, 3, 3)), np.empty((12, 12)), np.empty((6, 18))  # 9-DOF scratch
    p_ring = link_cmd.shape[1]
    for mbr in range(n):
        p = cp[mbr]
        st = cst[mbr]
        law = int(p[L_KIND])
        funnel = law == LAW_FPBSMC or law == LAW_PBC
        met = mets[mbr]
        cfg = mc[mbr]
        mmask = metric_mask[mbr]
        for k in range(k0, k1):
            t = k * dt
            j = k - k0
            # 1. measurement
            if plant_kind == 0:
                for i in range(3):
                    att[i] = x[mbr, i]
                    rate[i] = x[mbr, 3 + i]
            else:
                for i in range(3):
                    att[i] = x[mbr, 3 + i]
                rate[0], rate[1], rate[2] = kernel.euler_rates(
                    x[mbr, 3], x[mbr, 4], x[mbr, 12], x[mbr, 13], x[mbr, 14]
                )
            # 2. reference
            _reference(ref_kind[mbr], ref_p[mbr], ref_state[mbr], t, ref)
            for i in range(3):
                ra[i] = ref[0] * ref_mask[mbr, i]
                rr[i] = ref[1] * ref_mask[mbr, i]
                racc[i] = ref[2] * ref_mask[mbr, i]
            # 3. control
            ok = control_step(
                t, att, rate, ra, rr, racc, dt, p, c_inertia[mbr], c_inverse[mbr], c_mask[mbr], st, out
            )
            if not ok:
                held = kernel._mv(c_inertia[mbr], st[S_S1 : S_S1 + 3])
                for i in range(3):
                    out[0, i] = st[S_PREV + i]
                    out[1, i] = held[i] if p[O_ON] > 0 else 0.0
                    out[3, i] = 0.0
            # 4. command link (hil.sim.link.DelayedLink), the servos, the fault model (6) with its pipeline
            slot = k % p_ring
            for i in range(3):
                link_cmd[mbr, slot, i] = out[0, i]
            link_arrival[mbr, slot] = arrivals[mbr, j]
            newest = -1
            for q in range(p_ring):
                send = k - ((slot - q) % p_ring)
                if send >= 0 and link_arrival[mbr, q] == k and send > newest:
                    newest = send
            if newest > link_applied_step[mbr]:
                link_applied_step[mbr] = newest
                for i in range(3):
                    link_applied[mbr, i] = link_cmd[mbr, newest % p_ring, i]
            for i in range(3):
                servo_out[i] = link_applied[mbr, i]
            if servo_on[mbr]:  # hil.core.bldc.ServoBank.deliver
                for i in range(3):
                    if servo_kind[mbr, i] == 0:
                        continue
                    k_s = servo_ks[mbr, i]
                    travel = servo_travel[mbr, i]
                    theta_cmd = max(-travel, min(travel, link_applied[mbr, i] / k_s))
                    theta = servo_period(
                        servo_state[mbr, i], theta_cmd, servo_res[mbr, i], servo_field[mbr, i], dt,
                        servo_substeps[mbr, i], servo_p[mbr, i], servo_log,
                    )  # fmt: skip
                    servo_out[i] = k_s * theta
            depth = pipe_len[mbr]
            wslot = k % (depth + 1)
            for i in range(3):
                pipe[mbr, wslot, i] = servo_out[i]
            rslot = (k - depth) % (depth + 1)
            # fault schedule: the last segment started by t
            index = -1
            for s in range(n_segs[mbr]):
                if segs[mbr, s, SEG_START] <= t:
                    index = s
            for i in range(3):
                eff[i] = 1.0
                bias[i] = 0.0
            if index >= 0:
                seg = segs[mbr, index]
                b = seg[SEG_AMP] * math.sin(seg[SEG_FREQ] * t + seg[SEG_PHASE]) + seg[SEG_OFFSET]
                for i in range(3):
                    if fault_mask[mbr, i] > 0:
                        eff[i] = seg[SEG_EFF]
                    bias[i] = b * fault_mask[mbr, i]
            for i in range(3):
                if servo_physical[mbr]:  # the faults come from the motors themselves
                    delivered[i] = servo_out[i]
                else:
                    applied = pipe[mbr, rslot, i] if k >= depth else 0.0
                    delivered[i] = eff[i] * applied + bias[i]
            # 5. disturbance; 6. plant
            for i in range(3):
                tau[i] = delivered[i] + tau_d[mbr, j, i]
            if plant_kind == 0:
                second_order_step(x[mbr], tau, dt, so_inertia[mbr], so_inverse[mbr], rk, xs)
            else:
                kernel.rk4_into(
                    plant_time[mbr], x[mbr], dt, tau, nd_brakes, nd_sc, nd_coef, nd_ib, nd_jp, nd_if,
                    nd_rb, nd_rp, nd_pp, nd_pr, nd_pb, nd_m3, nd_a, nd_v,
                )  # fmt: skip
                plant_time[mbr] += dt
            # --- metrics (hil.sim.metrics.compute_metrics, accumulated) ----------------------------
            if met[M_BRANCH_SET] == 0.0:
                for i in range(3):
                    met[M_BRANCH + i] = 1.0 if att[i] - ra[i] >= 0.0 else 0.0
                met[M_BRANCH_SET] = 1.0
            width = _bound_value(t, cfg[MC_P0], cfg[MC_PTF], cfg[MC_TF], cfg[MC_V])
            magnitude = 0.0
            outside = False
            breached = False
            peak_torque = 0.0
            sq = 0.0
            for i in range(3):
                e = att[i] - ra[i]
                if not (math.isfinite(out[0, i]) and math.isfinite(att[i])):
                    met[M_NONFINITE] = 1.0
                if mmask[i] > 0:
                    magnitude = max(magnitude, abs(e))
                    upper = met[M_BRANCH + i] > 0.5
                    lo = cfg[MC_SIGMA] if upper else 1.0
                    hi = 1.0 if upper else cfg[MC_SIGMA]
                    if e < -lo * width or e > hi * width:
                        outside = True
                    if funnel and ok and out[3, i] > 0.5:
                        breached = True
                    peak_torque = max(peak_torque, abs(out[0, i]))
                    sq += e * e
            met[M_PEAK] = max(met[M_PEAK], magnitude)
            if t >= cfg[MC_ONSET]:
                met[M_PEAK_ONSET] = max(met[M_PEAK_ONSET], magnitude)
            if t >= cfg[MC_TF]:
                met[M_PEAK_TF] = max(met[M_PEAK_TF], magnitude)
                met[M_SQ_TF] += sq
                met[M_N_TF] += 1.0
                if outside:
                    met[M_OUTSIDE_TF] += 1.0
            if t >= cfg[MC_WINDOW_START]:
                met[M_FINAL] = max(met[M_FINAL], magnitude)
            if magnitude > cfg[MC_BAND]:
                met[M_LAST_UNSETTLED] = k
            if outside:
                met[M_OUTSIDE] += 1.0
            if breached:
                met[M_BREACH] += 1.0
            met[M_PEAK_TORQUE] = max(met[M_PEAK_TORQUE], peak_torque)
            if cfg[MC_OBSERVER] > 0:
                if plant_kind == 0:
                    for i in range(3):
                        if mmask[i] > 0:
                            d = delivered[i] - out[0, i] + tau_d[mbr, j, i]
                            fault = d - tau_d[mbr, j, i]
                            met[M_RES_SQ] += (out[1, i] - d) ** 2
                            met[M_D_SQ] += d * d
                            met[M_FAULT_SQ] += fault * fault
                            met[M_FAULTRES_SQ] += (out[1, i] - fault) ** 2
                            met[M_N_D] += 1.0
                else:
                    lg = lag[mbr]
                    if k >= 1:  # step k-1 is complete now: dw/dt by np.gradient's rule
                        acc = np.empty(3)
                        for i in range(3):
                            if k == 1:
                                acc[i] = (rate[i] - lg[LAG_R1 + i]) / dt
                            else:
                                acc[i] = (rate[i] - lg[LAG_R2 + i]) / (2.0 * dt)
                        _lumped_metrics(
                            met, acc, cfg, mmask, lg[LAG_R1 : LAG_R1 + 3], lg[LAG_CMD : LAG_CMD + 3],
                            lg[LAG_DHAT : LAG_DHAT + 3], lg[LAG_TAUD : LAG_TAUD + 3], c_inertia[mbr],
                        )  # fmt: skip
                    for i in range(3):
                        lg[LAG_R2 + i] = lg[LAG_R1 + i]
                        lg[LAG_R1 + i] = rate[i]
                        lg[LAG_CMD + i] = out[0, i]
                        lg[LAG_DHAT + i] = out[1, i]
                        lg[LAG_TAUD + i] = tau_d[mbr, j, i]
                    if k == steps - 1 and steps >= 2:  # the last step: one-sided difference
                        acc = np.empty(3)
                        for i in range(3):
                            acc[i] = (lg[LAG_R1 + i] - lg[LAG_R2 + i]) / dt
                        _lumped_metrics(
                            met, acc, cfg, mmask, lg[LAG_R1 : LAG_R1 + 3], lg[LAG_CMD : LAG_CMD + 3],
                            lg[LAG_DHAT : LAG_DHAT + 3], lg[LAG_TAUD : LAG_TAUD + 3], c_inertia[mbr],
                        )  # fmt: skip
            if record:
                for i in range(3):
                    traces[mbr, T_ATT, k, i] = att[i]
                    traces[mbr, T_RATE, k, i] = rate[i]
                    traces[mbr, T_REF, k, i] = ra[i]
                    traces[mbr, T_REF_RATE, k, i] = rr[i]
                    traces[mbr, T_CMD, k, i] = out[0, i]
                    traces[mbr, T_DEL, k, i] = delivered[i]
                    traces[mbr, T_TAUD, k, i] = tau_d[mbr, j, i]
                    traces[mbr, T_DHAT, k, i] = out[1, i]
                    traces[mbr, T_EFF, k, i] = eff[i]
                    traces[mbr, T_BIAS, k, i] = bias[i]
                    traces[mbr, T_BREACHED, k, i] = 1.0 if (funnel and ok and out[3, i] > 0.5) else 0.0
                bounds[mbr, k] = out[2, 0] if (funnel and ok) else math.nan


# --- the batch ---------------------------------------------------------------------------------


class BatchError(ValueError):
    """A set of cases that cannot share one batch, or a case the batch cannot run."""


def _plant_key(scenario: Scenario):
    plant = scenario.plant
    if plant.model == "nine_dof":
        return ("nine_dof", plant.parameter_set, repr(plant.nine_dof), tuple(plant.initial_attitude_rad))
    return ("second_order",)


def _vectorised(spec: NetemSpec, dt: float) -> bool:
    """Delay and uniform jitter only, never up to the queue limit: the link's draws vectorise."""
    plain = NetemSpec(delay_s=spec.delay_s, jitter_s=spec.jitter_s, text=spec.text, limit=spec.limit)
    return spec == plain and math.ceil((spec.delay_s + spec.jitter_s) / dt) + 2 < spec.limit


def general_link(case: BatchCase) -> bool:
    """The case's command link is drawn per step in Python (loss, duplicates, ...): a costlier run."""
    return bool(case.link_text) and not _vectorised(parse(case.link_text), case.scenario.scenario.step_s)


# Relative cost of one member-step, for sizing and ordering a campaign's batches (not for any
# result): bench_campaign measured 0.62 us (second order), 9.2 us (9-DOF) and ~3 us more for a
# general netem link.
STEP_COST = {"second_order": 1.0, "nine_dof": 15.0}
GENERAL_LINK_STEP_COST = 5.0


def run_cost(case: BatchCase) -> float:
    """A run's estimated cost in second-order member-steps."""
    sc = case.scenario
    return sc.steps * (
        STEP_COST.get(sc.plant.model, 1.0) + (GENERAL_LINK_STEP_COST if general_link(case) else 0)
    )


def batch_key(case: BatchCase) -> tuple:
    """Cases with the same key can share a batch: same step, steps and plant model."""
    sc = case.scenario
    return (sc.scenario.step_s, sc.steps, _plant_key(sc))


@dataclass
class BatchResult:
    """Per-member metrics (dicts as :func:`hil.sim.metrics.compute_metrics`), and traces if recorded."""

    cases: list[BatchCase]
    metrics: list[dict]
    traces: np.ndarray | None  # (N, channels, steps, 3)
    bounds: np.ndarray | None  # (N, steps)
    dt: float

    def member(self, i: int) -> SimulationResult:
        """Member ``i`` as a :class:`~hil.sim.simulator.SimulationResult` (needs ``record=True``)."""
        if self.traces is None:
            raise ValueError("run the batch with record=True to get per-step results")
        case, tr = self.cases[i], self.traces[i]
        sc = case.scenario
        steps = tr.shape[1]
        series = {name: tr[c].copy() for c, name in enumerate(TRACES) if name != "breached"}
        if sc.plant.model == "second_order":
            lumped = series["delivered_torque"] - series["commanded_torque"] + series["disturbance_torque"]
        else:
            inertia = sc.plant_inertia() * sc.plant.controller_inertia_scale
            lumped = model_mismatch_disturbance(series["rate"], series["commanded_torque"], inertia, self.dt)
        return SimulationResult(
            scenario=sc.scenario.name,
            controller=case.controller,
            observer=case.observer,
            time=np.arange(steps) * self.dt,
            lumped_disturbance=lumped,
            law_bound=self.bounds[i].copy(),
            breached=tr[T_BREACHED] > 0.5,
            **series,
        )


class BatchSimulator:
    """N cases stepped together; :meth:`run` returns their metrics (and traces with ``record``)."""

    def __init__(self, cases: list[BatchCase], record: bool = False) -> None:
        if not cases:
            raise BatchError("a batch needs at least one case")
        keys = {batch_key(c) for c in cases}
        if len(keys) > 1:
            raise BatchError(f"cases of one batch must share step, duration and plant model; got {keys}")
        self.cases = list(cases)
        self.record = record
        first = cases[0].scenario
        self.dt = first.scenario.step_s
        self.steps = first.steps
        self.plant_kind = 1 if first.plant.model == "nine_dof" else 0
        self._build()

    # -- arrays -------------------------------------------------------------------------------

    def _build(self) -> None:
        n, cases = len(self.cases), self.cases
        dt = self.dt
        self.x = np.zeros((n, 18))
        self.plant_time = np.zeros(n)
        self.so_inertia = np.zeros((n, 3, 3))
        self.so_inverse = np.zeros((n, 3, 3))
        self.cp = np.zeros((n, N_PARAMS))
        self.c_inertia = np.zeros((n, 3, 3))
        self.c_inverse = np.zeros((n, 3, 3))
        self.c_mask = np.ones((n, 3))
        self.cst = np.zeros((n, N_STATE))
        self.ref_kind = np.zeros(n, dtype=np.int64)
        self.ref_p = np.zeros((n, N_REF))
        self.ref_mask = np.zeros((n, 3))
        self.ref_state = np.zeros((n, 3))
        max_segs = max(1, max(len(c.scenario.faults) for c in cases))
        self.segs = np.zeros((n, max_segs, 6))
        self.n_segs = np.zeros(n, dtype=np.int64)
        self.fault_mask = np.zeros((n, 3))
        depth = np.array([c.scenario.scenario.actuation_delay_steps for c in cases], dtype=np.int64)
        self.pipe_len = depth
        self.pipe = np.zeros((n, int(depth.max()) + 1, 3))
        self.mc = np.zeros((n, N_MC))
        self.metric_mask = np.zeros((n, 3))
        self.mets = np.zeros((n, N_M))
        self.mets[:, M_LAST_UNSETTLED] = -1.0
        self.lag = np.zeros((n, N_LAG))
        self.servo_on = np.zeros(n, dtype=np.bool_)
        self.servo_kind = np.zeros((n, 3), dtype=np.int64)
        self.servo_p = np.zeros((n, 3, 12))
        self.servo_ks = np.ones((n, 3))
        self.servo_travel = np.ones((n, 3))
        self.servo_substeps = np.ones((n, 3), dtype=np.int64)
        self.servo_res = np.zeros((n, 3))
        self.servo_field = np.zeros((n, 3))
        self.servo_physical = np.zeros(n, dtype=np.bool_)
        self.servo_state = np.zeros((n, 3, 3))
        self.links = []
        self.noise = []
        ring = 1
        nine_dof = None
        for m, case in enumerate(cases):
            sc = case.scenario
            info = sc.scenario
            plant = build_plant(sc)
            if isinstance(plant, SecondOrderPlant):
                self.x[m, :6] = plant.state
                self.so_inertia[m] = plant.inertia
                self.so_inverse[m] = plant.inverse_inertia
            else:
                self.x[m] = plant.state
                nine_dof = plant.model
            inertia = np.ascontiguousarray(
                sc.plant_inertia() * sc.plant.controller_inertia_scale, dtype=float
            )
            gains = getattr(sc.gains, case.controller)
            self.cp[m] = control_parameters(
                case.controller, gains, sc.gains.smdo if case.observer else None, info.compensation,
                info.torque_limit_Nm,
            )  # fmt: skip
            self.cst[m] = initial_control_state(self.cp[m])
            self.c_inertia[m] = inertia
            self.c_inverse[m] = np.linalg.inv(inertia)
            if info.control_axes == "tracked":
                self.c_mask[m] = sc.axes_mask
            self._reference(m, sc)
            self._servos(m, sc)
            for s, seg in enumerate(sc.faults):
                self.segs[m, s] = [
                    seg.start_s, seg.efficiency, seg.bias_amplitude_Nm, seg.bias_frequency_rad_s,
                    seg.bias_phase_rad, seg.bias_offset_Nm,
                ]  # fmt: skip
            self.n_segs[m] = len(sc.faults)
            self.fault_mask[m] = sc.axes_mask
            # metrics configuration (hil.sim.metrics)
            g = sc.gains.fpbsmc
            onset = min(
                (f.start_s for f in sc.faults if f.efficiency < 1 or f.bias_amplitude_Nm or f.bias_offset_Nm),
                default=math.inf,
            )
            t_last = (self.steps - 1) * dt
            self.mc[m] = [
                g.Tf, sc.metrics.settle_band_rad or g.P_Tf, onset, t_last - sc.metrics.final_window_s,
                g.P0, g.P_Tf, g.v, g.sigma, 1.0 if case.observer else 0.0,
            ]  # fmt: skip
            self.metric_mask[m] = sc.axes_mask
            # command link and noise generators (the scalar blocks' own draws)
            spec = parse(case.link_text) if case.link_text else None
            if spec is not None:  # the ring holds the commands in flight: the longest delay, in steps
                ring = max(ring, int(math.ceil((spec.delay_s + spec.jitter_s) / dt)) + 2)
            self.links.append(self._link_stream(spec, case.link_rng_seed, dt))
            d = sc.disturbance
            self.noise.append(
                {"rng": np.random.default_rng(info.seed), "drawn": 0, "last": np.zeros(3), "std": d.std_Nm,
                 "sample": d.sample_time_s, "mask": sc.axes_mask.astype(float)}
                if d.kind == "white_noise" and d.std_Nm > 0 else None
            )  # fmt: skip
        self.link_cmd = np.zeros((n, ring, 3))
        self.link_arrival = np.full((n, ring), -1, dtype=np.int64)
        self.link_applied = np.zeros((n, 3))
        self.link_applied_step = np.full(n, -1, dtype=np.int64)
        if nine_dof is not None:
            self.nine_dof = (nine_dof.brakes, *nine_dof._arrays())
        else:
            unused = (np.zeros(2), np.zeros(kernel.N_SCALARS), np.zeros(len(kernel.COEFFICIENTS)))
            unused += (np.eye(3), np.eye(3), np.zeros((3, 3)), np.zeros(3), np.zeros(3))
            self.nine_dof = (*unused, np.zeros((1, 3)), np.zeros((1, 3, 3)), np.zeros((1, 2)))
        self.k = 0

    def _reference(self, m: int, sc: Scenario) -> None:
        ref, h = sc.reference, sc.scenario.step_s
        self.ref_mask[m] = sc.axes_mask
        if isinstance(ref, StepReference):
            self.ref_kind[m] = REF_TD
            self.ref_p[m] = [ref.final_rad, h, ref.speed_factor, ref.filter_steps * h, ref.start_s]
        elif isinstance(ref, SinusoidConfig):
            self.ref_kind[m] = REF_SINE
            self.ref_p[m, :4] = [ref.amplitude_rad, ref.frequency_rad_s, ref.phase_rad, ref.offset_rad]
        elif isinstance(ref, ChirpConfig):
            self.ref_kind[m] = REF_CHIRP
            self.ref_p[m] = [
                ref.amplitude_start_rad, ref.amplitude_end_rad, ref.frequency_start_rad_s,
                ref.frequency_end_rad_s, ref.sweep_s,
            ]  # fmt: skip
        else:  # pragma: no cover - the scenario schema admits no other kind
            raise BatchError(f"reference kind {type(ref).__name__} is not in the batch simulator")

    def _servos(self, m: int, sc: Scenario) -> None:
        """The scenario's ``[servo]`` on all three channels, as :func:`hil.config.scenario.build_actuator`."""
        config = sc.servo
        if config is None:
            return
        self.servo_on[m] = True
        self.servo_physical[m] = config.fault_source == "physical"
        for i in range(3):
            self.servo_kind[m, i] = 0 if config.dynamics == "ideal" else 1
            self.servo_ks[m, i] = config.effectiveness_Nm_per_rad
            self.servo_travel[m, i] = config.travel_rad
            self.servo_substeps[m, i] = config.substeps
            if config.dynamics != "ideal":
                self.servo_p[m, i] = pack(config)
            resistance, field = config.resistance_ohm, 0.0
            if config.fault_source == "physical":
                resistance = config.resistance_ohm / config.efficiency_from_temperature(
                    config.winding_temperature_C
                )
                field = config.field_torque_Nm
            self.servo_res[m, i] = resistance
            self.servo_field[m, i] = field

    @staticmethod
    def _link_stream(spec, seed: int, dt: float):
        """The command link's open-loop draws, as :class:`hil.sim.link.DelayedLink` makes them.

        Delay with uniform jitter only (the common case): vectorised, the draws
        :class:`hil.core.netem.Impairment` makes (five at construction, then one per packet when it
        jitters). Any other netem spec (loss, duplicates, corruption, reordering, rate, limit,
        correlations, distributions): that member's own ``Impairment``, called per step exactly as
        the scalar link calls it. Either way the link does not depend on the loop, so its arrival
        steps are drawn a chunk ahead."""
        if spec is None:
            return None
        if _vectorised(spec, dt):
            rng = np.random.default_rng(seed)
            rng.random(5)
            return {"rng": rng, "delay": spec.delay_s, "jitter": spec.jitter_s}
        return {"impairment": Impairment(spec, seed), "pending": []}  # pending: arrival steps (a heap)

    @staticmethod
    def _general_arrivals(link: dict, k0: int, k1: int, dt: float, out: np.ndarray) -> None:
        """``out[j]``: the step at which the command sent at step ``k0 + j`` first arrives intact,
        -1 if never (:meth:`hil.sim.link.DelayedLink.deliver`, step by step)."""
        impairment, pending = link["impairment"], link["pending"]
        for j in range(k1 - k0):
            k = k0 + j
            t = k * dt
            while pending and pending[0] <= k:
                heapq.heappop(pending)
            impairment.queued = len(pending)
            first = -1
            for due, packet in impairment.schedule(COMMAND_DATAGRAM, t):
                if packet != COMMAND_DATAGRAM:
                    continue  # corrupted: dropped by the CRC
                arrival = k + max(0, math.ceil((due - t) / dt - 1e-9))
                heapq.heappush(pending, arrival)
                first = arrival if first < 0 else min(first, arrival)
            out[j] = first

    def _grow_link_ring(self, size: int) -> None:
        """A longer ring of commands in flight, at a chunk boundary: each kept command moves to its
        send step's slot in the new ring."""
        old_cmd, old_arrival = self.link_cmd, self.link_arrival
        ring = old_cmd.shape[1]
        n = old_cmd.shape[0]
        self.link_cmd = np.zeros((n, size, 3))
        self.link_arrival = np.full((n, size), -1, dtype=np.int64)
        for send in range(max(0, self.k - ring), self.k):
            self.link_cmd[:, send % size] = old_cmd[:, send % ring]
            self.link_arrival[:, send % size] = old_arrival[:, send % ring]

    def _chunk_inputs(self, k0: int, k1: int) -> tuple[np.ndarray, np.ndarray]:
        n, dt = len(self.cases), self.dt
        t = np.arange(k0, k1) * dt
        arrivals = np.tile(np.arange(k0, k1, dtype=np.int64), (n, 1))
        tau_d = np.zeros((n, k1 - k0, 3))
        for m in range(n):
            link = self.links[m]
            if link is not None and "impairment" in link:
                self._general_arrivals(link, k0, k1, dt, arrivals[m])
            elif link is not None:
                if link["jitter"] > 0:
                    u = link["rng"].random(k1 - k0)
                    value = np.maximum(0.0, link["delay"] + link["jitter"] * (2.0 * u - 1.0))
                else:
                    value = np.full(k1 - k0, link["delay"])
                due = t + value
                arrivals[m] += np.maximum(0, np.ceil((due - t) / dt - 1e-9)).astype(np.int64)
            noise = self.noise[m]
            if noise is not None:
                index = np.floor(t / noise["sample"] + 1e-9).astype(np.int64)
                fresh = max(0, int(index[-1]) + 1 - noise["drawn"])
                drawn = (noise["std"] * noise["rng"].standard_normal((fresh, 3))) * noise["mask"]
                table = np.concatenate([noise["last"][None, :], drawn])
                tau_d[m] = table[index - (noise["drawn"] - 1)]
                noise["drawn"] += fresh
                noise["last"] = table[-1]
        lag = int((arrivals - np.arange(k0, k1)).max(initial=0))  # lost commands (-1) lag less than 0
        if lag + 2 > self.link_cmd.shape[1]:  # a command stays in flight longer than the ring holds
            self._grow_link_ring(max(lag + 2, 2 * self.link_cmd.shape[1]))
        return arrivals, tau_d

    # -- running ------------------------------------------------------------------------------

    def run(self, chunk_steps: int = 1000, progress=None) -> BatchResult:
        """Step every member to the end; ``progress(done_steps, steps)`` after each chunk."""
        n = len(self.cases)
        traces = np.zeros((n, len(TRACES), self.steps, 3)) if self.record else np.zeros((1, 1, 1, 1))
        bounds = np.zeros((n, self.steps)) if self.record else np.zeros((1, 1))
        while self.k < self.steps:
            k1 = min(self.steps, self.k + chunk_steps)
            arrivals, tau_d = self._chunk_inputs(self.k, k1)
            _advance(
                self.k, k1, self.steps, self.dt, self.plant_kind,
                self.x, self.plant_time, self.so_inertia, self.so_inverse, *self.nine_dof,
                self.cp, self.c_inertia, self.c_inverse, self.c_mask, self.cst,
                self.ref_kind, self.ref_p, self.ref_mask, self.ref_state,
                self.segs, self.n_segs, self.fault_mask, self.pipe, self.pipe_len,
                self.link_cmd, self.link_arrival, self.link_applied, self.link_applied_step, arrivals,
                self.servo_on, self.servo_kind, self.servo_p, self.servo_ks, self.servo_travel,
                self.servo_substeps, self.servo_res, self.servo_field, self.servo_physical, self.servo_state,
                tau_d, self.mc, self.metric_mask, self.mets, self.lag,
                self.record, traces, bounds,
            )  # fmt: skip
            self.k = k1
            if progress is not None:
                progress(self.k, self.steps)
        return BatchResult(
            self.cases,
            [self._metrics(m) for m in range(n)],
            traces if self.record else None,
            bounds if self.record else None,
            self.dt,
        )

    def _metrics(self, m: int) -> dict:
        """Member ``m``'s accumulators as the dict of :func:`hil.sim.metrics.compute_metrics`."""
        case, met, cfg = self.cases[m], self.mets[m], self.mc[m]
        sc = case.scenario
        h, steps = self.dt, self.steps
        t_last = (steps - 1) * h
        n_axes = int(self.metric_mask[m].sum())
        onset = None if math.isinf(cfg[MC_ONSET]) else float(cfg[MC_ONSET])
        last = int(met[M_LAST_UNSETTLED])
        settling = 0.0 if last < 0 else (None if last == steps - 1 else float((last + 1) * h))
        after_tf = met[M_N_TF] > 0
        out = {
            "scenario": sc.scenario.name,
            "experiment": sc.scenario.experiment,
            "controller": case.controller,
            "smdo": bool(case.observer),
            "duration_s": float(t_last + h),
            "peak_error_rad": float(met[M_PEAK]),
            "fault_onset_s": onset,
            "peak_error_after_onset_rad": float(met[M_PEAK_ONSET])
            if onset is not None and onset <= t_last
            else None,
            "peak_error_after_tf_rad": float(met[M_PEAK_TF]) if after_tf else None,
            "P0_rad": sc.gains.fpbsmc.P0,
            "rms_error_after_tf_rad": float(np.sqrt(met[M_SQ_TF] / (met[M_N_TF] * n_axes)))
            if after_tf
            else None,
            "final_error_rad": float(met[M_FINAL]),
            "settle_band_rad": float(cfg[MC_BAND]),
            "settling_time_s": settling,
            "time_outside_bound_s": float(met[M_OUTSIDE] * h),
            "time_outside_bound_after_tf_s": float(met[M_OUTSIDE_TF] * h),
            "breach_steps": int(met[M_BREACH]),
            "peak_torque_Nm": float(met[M_PEAK_TORQUE]),
            "finite": not bool(met[M_NONFINITE]),
            "disturbance_estimate_rms_error": None,
            "disturbance_estimate_relative_error": None,
            "fault_estimate_relative_error": None,
        }
        if case.observer and met[M_N_D] > 0:
            count = met[M_N_D]
            rms_residual = float(np.sqrt(met[M_RES_SQ] / count))
            rms_true = float(np.sqrt(met[M_D_SQ] / count))
            rms_fault = float(np.sqrt(met[M_FAULT_SQ] / count))
            out["disturbance_estimate_rms_error"] = rms_residual
            out["disturbance_estimate_relative_error"] = rms_residual / rms_true if rms_true > 0 else None
            out["fault_estimate_relative_error"] = (
                float(np.sqrt(met[M_FAULTRES_SQ] / count)) / rms_fault if rms_fault > 0 else None
            )
        return out
