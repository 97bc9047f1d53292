"""Vectorised batch simulator: N closed-loop runs stepped at once, records with a leading batch axis.

Every member is one case: a scenario (plant, reference, faults, noise seed, gains, the controller's
``Ip``), a controller, the SMDO on or off, and a netem command link. Each member computes exactly
the closed loop of :mod:`hil.sim.simulator`, by the kernels its blocks call (same order per step):

1. measurement of the plant (second-order (3) or 9-DOF (1));
2. reference ``x1d`` and derivatives (the TD step per SPEC 7, a sinusoid or a chirp:
   :func:`hil.core.references.reference_sample`);
3. the control step (:func:`hil.core.controllers.compiled.control_step`: SMDO (9)-(20), the law
   (53), (54), (56) or (57), E1 compensation, mask, limit);
4. the command link (:func:`hil.sim.link.link_step`, the newest arrived command applied); the BLDC
   servos when the scenario has ``[servo]`` (:func:`hil.core.bldc.servo_delivery`); then the fault
   model (6) with its delay (:func:`hil.core.faults.faulty_delivery`; not with
   ``fault_source = "physical"``, as in ``ServoActuator``);
5. ``tau_d`` (band-limited white noise, :class:`hil.core.disturbances.WhiteNoiseTorque`);
6. one RK4 step of the plant under ``tau_c + tau_d``;
7. the metrics of :mod:`hil.sim.metrics`, accumulated (:func:`hil.sim.metrics.accumulate_tracking`
   and :func:`hil.sim.metrics.accumulate_estimate`: no per-step arrays).

The state of all members lives in one record array ``(N,)`` of ``MEMBER`` records, each made of the
records of its blocks, beside three arrays whose size varies between batches (fault segments,
delay buffers, command rings); one compiled call advances every member over a chunk of steps
(members outer, steps inner: each member's state stays in cache). Open-loop random draws (noise,
link delays and losses) are made per chunk by the very objects the scalar blocks use, so member
``i`` equals the scalar run of case ``i`` (``tests/test_batch.py``: to 1e-9). Per-step traces are
kept only when asked (``record=True``).

A user's law (:mod:`hil.config.controllers`) is Python that no kernel can call: its members fall
back to the scalar simulator (:func:`simulate_case`), one after the other, with one line saying so
and the speed they got (:attr:`BatchResult.fallback`); their results are the scalar runs', exactly.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

from hil.config.controllers import is_builtin
from hil.config.scenario import (
    RunBlocks,
    Scenario,
    build_actuation,
    build_disturbance,
    build_plant,
    build_reference,
    build_run,
)
from hil.core.actuation import (
    ACTUATION,
    ACTUATION_STATE,
    BRAKES,
    IDEAL,
    actuation_step,
    brake_effectiveness,
    initial_actuation_state,
)
from hil.core.bldc import SERVO_CHANNEL, SERVO_STATE, initial_servo_state, servo_channel, servo_delivery
from hil.core.controllers.base import LawFailure
from hil.core.controllers.compiled import (
    CONTROL_OUTPUT,
    CONTROL_PARAMETERS,
    CONTROL_STATE,
    control_parameters,
    control_step,
    hold_output,
    initial_control_state,
)
from hil.core.faults import DELAY_LINE, fault_at, faulty_delivery, segment_table
from hil.core.netem import Impairment, parse
from hil.core.plants import nine_dof_kernel as kernel
from hil.core.plants.second_order import SecondOrderPlant
from hil.core.plants.second_order import rk4_step as second_order_step
from hil.core.references import REFERENCE_PARAMETERS, REFERENCE_STATE, reference_sample
from hil.sim.link import (
    LINK_STATE,
    CommandArrivals,
    DelayedLink,
    command_link_text,
    command_ring,
    grown_ring,
    link_state,
    link_step,
    plain,
)
from hil.sim.metrics import (
    METRIC_CONFIG,
    METRIC_SUMS,
    accumulate_estimate,
    accumulate_tracking,
    compute_metrics,
    failed_run_metrics,
    initial_sums,
    metric_config,
    metrics_from_sums,
)
from hil.sim.simulator import SimulationResult, mismatch_torque, model_mismatch_disturbance, simulate_blocks

FloatArray = NDArray[np.float64]
RecordArray = NDArray[np.void]  # records of a structured dtype; one of them is an ``np.record``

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


def scalar_blocks(case: BatchCase) -> RunBlocks:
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


# --- the records of a member -------------------------------------------------------------------

SECOND_ORDER, NINE_DOF = 0, 1  # plant kinds

# the plant: its state (second order: the first 6 of the 18), time, and the second-order model's Ip
PLANT = np.dtype(
    [
        ("state", np.float64, (18,)),
        ("time", np.float64),
        ("inertia", np.float64, (3, 3)),
        ("inverse_inertia", np.float64, (3, 3)),
    ],
    align=True,
)
# what stands between the link and the plant: the servos (if any), and the fault model (6) on its axes
ACTUATOR = np.dtype(
    [("servos", np.bool_), ("physical_faults", np.bool_), ("fault_mask", np.float64, (3,))], align=True
)
# the 9-DOF's true lumped disturbance needs the next step's rate (central differences): the rate of
# steps k-1 and k-2, and of step k-1 the command, D_hat and tau_d
LUMPED_LAG = np.dtype(
    [
        ("rate", np.float64, (3,)),
        ("rate_before", np.float64, (3,)),
        ("torque", np.float64, (3,)),
        ("estimate", np.float64, (3,)),
        ("disturbance", np.float64, (3,)),
    ],
    align=True,
)
# one step's scratch values (shared by the members, one after the other)
WORK = np.dtype(
    [
        ("attitude", np.float64, (3,)),
        ("rate", np.float64, (3,)),
        ("reference", np.float64, (3, 3)),  # x1d, dx1d/dt, d2x1d/dt2
        ("servo_torque", np.float64, (3,)),
        ("applied", np.float64, (3,)),  # the [actuator]'s applied torque (hil.core.actuation)
        ("efficiency", np.float64, (3,)),
        ("bias", np.float64, (3,)),
        ("delivered", np.float64, (3,)),
        ("disturbance", np.float64, (3,)),  # tau_d
        ("torque", np.float64, (3,)),  # on the plant: delivered + tau_d
        ("lumped", np.float64, (3,)),
        ("acceleration", np.float64, (3,)),
        ("slopes", np.float64, (4, 6)),  # the second-order RK4's stages
        ("probe", np.float64, (6,)),
        ("nine_dof_matrices", np.float64, (kernel.N_M3, 3, 3)),  # the 9-DOF RK4's scratch
        ("nine_dof_system", np.float64, (12, 12)),
        ("nine_dof_stages", np.float64, (6, 18)),
        ("control", CONTROL_OUTPUT),  # the control step's output
    ],
    align=True,
)
# the per-step traces (record=True), as SimulationResult's series
TRACE_SERIES = (
    "attitude rate reference reference_rate commanded_torque delivered_torque disturbance_torque "
    "disturbance_estimate efficiency bias applied_torque"
).split()
TRACE = np.dtype(
    [(name, np.float64, (3,)) for name in TRACE_SERIES]
    + [("breached", np.uint8, (3,)), ("law_bound", np.float64)],
    align=True,
)
# one member: the records of its blocks. What varies in size between batches lives beside it, one
# row per member: the fault segments (FAULT_SEGMENT), the delay line's buffer (longest delay + 1, 3)
# and the ring of commands in flight (COMMAND_RING)
MEMBER = np.dtype(
    [
        ("plant", PLANT),
        ("control", CONTROL_PARAMETERS),
        ("control_state", CONTROL_STATE),
        ("reference", REFERENCE_PARAMETERS),
        ("reference_state", REFERENCE_STATE),
        ("link", LINK_STATE),
        ("actuator", ACTUATOR),
        ("actuation", ACTUATION),
        ("actuation_state", ACTUATION_STATE),
        ("servo_channels", SERVO_CHANNEL, (3,)),
        ("servo_states", SERVO_STATE, (3,)),
        ("delay_line", DELAY_LINE),
        ("metric_config", METRIC_CONFIG),
        ("metric_sums", METRIC_SUMS),
        ("lag", LUMPED_LAG),
    ],
    align=True,
)


class Chunk(NamedTuple):
    """The open-loop inputs of a chunk of steps: per member and step, the step the command sent then
    arrives at, and ``tau_d``."""

    arrivals: np.ndarray  # (N, steps) int64
    disturbance: np.ndarray  # (N, steps, 3)


class NineDofArrays(NamedTuple):
    """The 9-DOF model's arguments (:func:`hil.core.plants.nine_dof_kernel.rk4_into`)."""

    brakes: np.ndarray
    model: np.ndarray  # 0-d MODEL
    panels: np.ndarray  # PANEL rows


def _unused_nine_dof() -> NineDofArrays:
    return NineDofArrays(np.zeros(2), np.zeros((), kernel.MODEL), np.zeros(0, kernel.PANEL))


# --- the compiled closed loop ------------------------------------------------------------------


@njit(cache=True, inline="always")
def _measure(plant_kind: int, plant: np.record, attitude: FloatArray, rate: FloatArray) -> None:
    """The attitude and its rate: the second-order state, or the 9-DOF parafoil's Euler angles and
    their time derivative."""
    x = plant.state
    if plant_kind == SECOND_ORDER:
        for i in range(3):  # (3): attitude, then its rate
            attitude[i] = x[i]
            rate[i] = x[3 + i]
    else:
        a, w = kernel.ATTITUDE_P, kernel.RATE_P
        for i in range(3):
            attitude[i] = x[a + i]
        rate[0], rate[1], rate[2] = kernel.euler_rates(x[a], x[a + 1], x[w], x[w + 1], x[w + 2])


@njit(cache=True, inline="always")
def _actuate(
    t: float, dt: float, member: np.record, faults: RecordArray, delay_buffer: FloatArray, work: np.record
) -> None:
    """The applied command through the servos (if any), then the fault model (6) behind its delay:
    ``work.delivered``, with ``eta`` and ``T'_e`` of the schedule in ``work.efficiency``, ``work.bias``."""
    actuator = member.actuator
    if member.actuation.kind == IDEAL:  # the paper's torque: what the law sent is what it applied
        applied = member.link.applied
        for i in range(3):
            work.applied[i] = work.control.torque[i]
    else:
        applied = work.applied
        actuation_step(member.actuation, member.actuation_state, member.link.applied, dt, applied)
        for i in range(3):  # the law and its SMDO see the applied torque, not the command
            member.control_state.previous_torque[i] = applied[i]
    if actuator.servos:
        servo_delivery(member.servo_channels, member.servo_states, applied, dt, work.servo_torque)
    else:
        for i in range(3):
            work.servo_torque[i] = applied[i]
    if actuator.physical_faults:  # the faults come from the motors themselves
        fault_at(faults, actuator.fault_mask, t, work.efficiency, work.bias)
        for i in range(3):
            work.delivered[i] = work.servo_torque[i]
    else:
        faulty_delivery(
            faults, actuator.fault_mask, member.delay_line, delay_buffer, t, work.servo_torque,
            work.efficiency, work.bias, work.delivered,
        )  # fmt: skip


@njit(cache=True, inline="always")
def _plant_step(
    plant_kind: int, plant: np.record, nine_dof: NineDofArrays, brakes: FloatArray, work: np.record, dt: float
) -> None:
    """One RK4 step of the plant under ``work.torque`` and the 9-DOF's ``brakes``, held over the step."""
    if plant_kind == SECOND_ORDER:
        second_order_step(
            plant.state, work.torque, dt, plant.inertia, plant.inverse_inertia, work.slopes, work.probe
        )
    else:
        nd = nine_dof
        kernel.rk4_into(
            plant.time, plant.state, dt, work.torque, brakes, nd.model, nd.panels,
            work.nine_dof_matrices, work.nine_dof_system, work.nine_dof_stages,
        )  # fmt: skip
        plant.time += dt


@njit(cache=True, inline="always")
def _lagged_estimate(
    k: int,
    dt: float,
    steps: int,
    config: np.record,
    sums: np.record,
    inertia: FloatArray,
    lag: np.record,
    work: np.record,
    out: np.record,
    tau_d: FloatArray,
) -> None:
    """The D_hat sums of the 9-DOF: step ``k - 1``'s true D (:func:`hil.sim.simulator.mismatch_torque`)
    once step ``k``'s rate is known, ``dw/dt`` by ``np.gradient``'s rule; the last step one-sided."""
    if k >= 1:
        for i in range(3):
            if k == 1:
                work.acceleration[i] = (work.rate[i] - lag.rate[i]) / dt
            else:
                work.acceleration[i] = (work.rate[i] - lag.rate_before[i]) / (2.0 * dt)
        mismatch_torque(inertia, lag.rate, work.acceleration, lag.torque, work.lumped)
        accumulate_estimate(config, sums, lag.estimate, work.lumped, lag.disturbance)
    for i in range(3):
        lag.rate_before[i] = lag.rate[i]
        lag.rate[i] = work.rate[i]
        lag.torque[i] = work.applied[i]
        lag.estimate[i] = out.disturbance_estimate[i]
        lag.disturbance[i] = tau_d[i]
    if k == steps - 1 and steps >= 2:
        for i in range(3):
            work.acceleration[i] = (lag.rate[i] - lag.rate_before[i]) / dt
        mismatch_torque(inertia, lag.rate, work.acceleration, lag.torque, work.lumped)
        accumulate_estimate(config, sums, lag.estimate, work.lumped, lag.disturbance)


@njit(cache=True, inline="always")
def _accumulate(
    k: int,
    t: float,
    dt: float,
    steps: int,
    plant_kind: int,
    member: np.record,
    work: np.record,
    tau_d: FloatArray,
) -> None:
    """The step's metrics (:mod:`hil.sim.metrics`); with the SMDO, ``D_hat`` against the true D:
    ``tau_c - tau + tau_d`` on the second-order plant (SPEC 3), the model mismatch on the 9-DOF."""
    config, sums, out = member.metric_config, member.metric_sums, work.control
    accumulate_tracking(
        config, sums, t, work.attitude, work.reference[0], out.torque, work.applied, out.breached
    )
    control = member.control
    if not control.observer_on:
        return
    if plant_kind == SECOND_ORDER:
        for i in range(3):
            work.lumped[i] = work.delivered[i] - work.applied[i] + tau_d[i]
        accumulate_estimate(config, sums, out.disturbance_estimate, work.lumped, tau_d)
    else:
        _lagged_estimate(k, dt, steps, config, sums, control.inertia, member.lag, work, out, tau_d)


@njit(cache=True, inline="always")
def _record(row: np.record, work: np.record) -> None:
    """One step's traces."""
    out, tau_d = work.control, work.disturbance
    for i in range(3):
        row.attitude[i] = work.attitude[i]
        row.rate[i] = work.rate[i]
        row.reference[i] = work.reference[0, i]
        row.reference_rate[i] = work.reference[1, i]
        row.commanded_torque[i] = out.torque[i]
        row.delivered_torque[i] = work.delivered[i]
        row.disturbance_torque[i] = tau_d[i]
        row.disturbance_estimate[i] = out.disturbance_estimate[i]
        row.efficiency[i] = work.efficiency[i]
        row.bias[i] = work.bias[i]
        row.applied_torque[i] = work.applied[i]
        row.breached[i] = out.breached[i]
    row.law_bound = out.bound[0]


@njit(cache=True, inline="always")
def closed_loop_step(
    k: int,
    dt: float,
    steps: int,
    plant_kind: int,
    nine_dof: NineDofArrays,
    member: np.record,
    faults: RecordArray,
    delay_buffer: FloatArray,
    link_ring: RecordArray,
    arrival: int,
    work: np.record,
) -> None:
    """Step ``k`` of one member: the closed loop of :mod:`hil.sim.simulator`, by its blocks' kernels.
    ``arrival``: the step the command sent now arrives at; ``work.disturbance``: tau_d."""
    t = k * dt
    plant, out, tau_d = member.plant, work.control, work.disturbance
    _measure(plant_kind, plant, work.attitude, work.rate)
    reference_sample(member.reference, member.reference_state, t, work.reference)
    params, state, ref = member.control, member.control_state, work.reference
    if not control_step(t, work.attitude, work.rate, ref[0], ref[1], ref[2], dt, params, state, out):
        hold_output(params, state, out)
    link_step(link_ring, member.link, k, out.torque, arrival)
    act, act_state = member.actuation, member.actuation_state
    brakes = act.kind == BRAKES and plant_kind != SECOND_ORDER
    if brakes and act.local:
        nd = nine_dof
        brake_effectiveness(
            plant.time, plant.state, act_state.brakes, nd.model[()], nd.panels, act_state.effectiveness
        )
    _actuate(t, dt, member, faults, delay_buffer, work)
    for i in range(3):  # under brakes the canopy makes the applied torque itself, from the deflections
        work.torque[i] = work.delivered[i] + tau_d[i] - (work.applied[i] if brakes else 0.0)
    _plant_step(plant_kind, plant, nine_dof, act_state.brakes, work, dt)
    _accumulate(k, t, dt, steps, plant_kind, member, work, tau_d)


@njit(cache=True)
def _advance(
    k0: int,
    dt: float,
    steps: int,
    plant_kind: int,
    nine_dof: NineDofArrays,
    members: RecordArray,
    faults: RecordArray,
    delay_buffer: FloatArray,
    link_ring: RecordArray,
    chunk: Chunk,
    work: RecordArray,
    traces: RecordArray,
) -> None:
    """Advance every member over the chunk of steps from ``k0``; ``chunk``: the chunk's open-loop
    inputs; the traces of every step into ``traces`` when it has a row per member."""
    k1 = k0 + chunk.arrivals.shape[1]
    w = work[0]
    record = traces.shape[0] > 0
    for m in range(members.shape[0]):
        member, segments, buffer, ring = members[m], faults[m], delay_buffer[m], link_ring[m]
        arrivals, disturbance = chunk.arrivals[m], chunk.disturbance[m]
        for k in range(k0, k1):
            j = k - k0
            for i in range(3):
                w.disturbance[i] = disturbance[j, i]
            closed_loop_step(
                k, dt, steps, plant_kind, nine_dof, member, segments, buffer, ring, arrivals[j], w
            )
            if record:
                _record(traces[m, k], w)


# --- the batch ---------------------------------------------------------------------------------


class BatchError(ValueError):
    """A set of cases that cannot share one batch, or a case the batch cannot run."""


def _plant_key(scenario: Scenario) -> tuple[object, ...]:
    plant = scenario.plant
    if plant.model == "nine_dof":
        return ("nine_dof", plant.parameter_set, repr(plant.nine_dof), tuple(plant.initial_attitude_rad))
    return ("second_order",)


def general_link(case: BatchCase) -> bool:
    """The case's command link is drawn per step in Python (loss, duplicates, ...): a costlier run."""
    return bool(case.link_text) and not plain(parse(case.link_text), case.scenario.scenario.step_s)


# Relative cost of one member-step, for sizing and ordering a campaign's batches (not for any
# result): bench_campaign measured 0.62 us (second order), 9.2 us (9-DOF) and ~3 us more for a
# general netem link.
STEP_COST = {"second_order": 1.0, "nine_dof": 15.0}
GENERAL_LINK_STEP_COST = 5.0
SCALAR_STEP_COST = 60.0  # a user's law, stepped by the scalar simulator (PID example: ~40 us a step)


def compiled(case: BatchCase) -> bool:
    """The case's law is one of the paper's, which the batch's kernels run (else: scalar fallback)."""
    return is_builtin(case.controller)


def run_cost(case: BatchCase) -> float:
    """A run's estimated cost in second-order member-steps."""
    sc = case.scenario
    return sc.steps * (
        STEP_COST.get(sc.plant.model, 1.0)
        + (GENERAL_LINK_STEP_COST if general_link(case) else 0)
        + (0 if compiled(case) else SCALAR_STEP_COST)
    )


def batch_key(case: BatchCase) -> tuple[object, ...]:
    """Cases with the same key can share a batch: same step, steps and plant model."""
    sc = case.scenario
    return (sc.scenario.step_s, sc.steps, _plant_key(sc))


@dataclass
class BatchResult:
    """Per-member metrics (dicts as :func:`hil.sim.metrics.compute_metrics`), and traces if recorded."""

    cases: list[BatchCase]
    metrics: list[dict]
    traces: np.ndarray | None  # TRACE records (N, steps)
    dt: float
    # the members that fell back to the scalar simulator: how many, their speed, and the line saying so
    fallback: dict | None = None

    def member(self, i: int) -> SimulationResult:
        """Member ``i`` as a :class:`~hil.sim.simulator.SimulationResult` (needs ``record=True``)."""
        if self.traces is None:
            raise ValueError("run the batch with record=True to get per-step results")
        case, tr = self.cases[i], self.traces[i]
        sc = case.scenario
        series = {name: tr[name].copy() for name in TRACE_SERIES}
        if sc.plant.model == "second_order":
            lumped = series["delivered_torque"] - series["applied_torque"] + series["disturbance_torque"]
        else:
            inertia = sc.plant_inertia() * sc.plant.controller_inertia_scale
            lumped = model_mismatch_disturbance(series["rate"], series["applied_torque"], inertia, self.dt)
        return SimulationResult(
            scenario=sc.scenario.name,
            controller=case.controller,
            observer=case.observer,
            time=np.arange(len(tr)) * self.dt,
            lumped_disturbance=lumped,
            law_bound=tr["law_bound"].copy(),
            breached=tr["breached"] > 0,
            **series,
        )


class BatchSimulator:
    """N cases stepped together; :meth:`run` returns their metrics (and traces with ``record``).

    The cases of a user's law run in the scalar simulator instead (see the module's docstring);
    ``log`` gets the line that says so.
    """

    def __init__(
        self, cases: list[BatchCase], record: bool = False, log: Callable[[str], object] | None = None
    ) -> None:
        if not cases:
            raise BatchError("a batch needs at least one case")
        keys = {batch_key(c) for c in cases}
        if len(keys) > 1:
            raise BatchError(f"cases of one batch must share step, duration and plant model; got {keys}")
        self.all_cases = list(cases)
        self.cases = [c for c in cases if compiled(c)]  # the members the kernels step
        self.log = log
        self.record = record
        first = cases[0].scenario
        self.dt = first.scenario.step_s
        self.steps = first.steps
        self.plant_kind = NINE_DOF if first.plant.model == "nine_dof" else SECOND_ORDER
        if self.cases:
            self._build()

    # -- records ------------------------------------------------------------------------------

    def _build(self) -> None:
        n, cases, dt = len(self.cases), self.cases, self.dt
        segments = max(1, max(len(c.scenario.faults) for c in cases))
        depth = max(c.scenario.scenario.actuation_delay_steps for c in cases)
        self.members = np.zeros(n, MEMBER)
        self.members["servo_states"] = initial_servo_state(n * 3).reshape(n, 3)
        self.members["link"] = link_state((n,))
        self.members["metric_sums"] = initial_sums((n,))
        self.faults = np.stack([segment_table(c.scenario.faults, segments) for c in cases])
        self.delay_buffer = np.zeros((n, depth + 1, 3))
        self.links: list[CommandArrivals | None] = []
        self.noise = []
        ring = 1
        self.nine_dof = _unused_nine_dof()
        for m, case in enumerate(cases):
            sc = case.scenario
            info = sc.scenario
            self._plant(m, sc)
            inertia = sc.plant_inertia() * sc.plant.controller_inertia_scale
            control = control_parameters(
                case.controller, getattr(sc.gains, case.controller), sc.gains.smdo if case.observer else None,
                info.compensation, info.torque_limit_Nm, inertia,
                sc.axes_mask if info.control_axes == "tracked" else None,
            )  # fmt: skip
            self.members["control"][m] = control[0]
            self.members["control_state"][m] = initial_control_state(control)[0]
            self.members["reference"][m] = build_reference(sc).parameters[0]
            self.members["actuator"]["fault_mask"][m] = sc.axes_mask
            self.members["delay_line"]["delay_steps"][m] = info.actuation_delay_steps
            actuation = build_actuation(sc)
            self.members["actuation"][m] = actuation[0]
            self.members["actuation_state"][m] = initial_actuation_state(actuation)[0]
            self._servos(m, sc)
            self.members["metric_config"][m] = metric_config(sc, (self.steps - 1) * dt)[0]
            # command link and noise: the scalar blocks' own draws
            spec = parse(case.link_text) if case.link_text else None
            if spec is not None:  # the ring holds the commands in flight: the longest delay, in steps
                ring = max(ring, int(np.ceil((spec.delay_s + spec.jitter_s) / dt)) + 2)
            self.links.append(CommandArrivals(spec, case.link_rng_seed, dt) if spec is not None else None)
            self.noise.append(build_disturbance(sc))
        self.link_ring = command_ring(ring, (n,))
        self.work = np.zeros(1, WORK)
        self.k = 0

    def _plant(self, m: int, sc: Scenario) -> None:
        plant, records = build_plant(sc), self.members["plant"]
        if isinstance(plant, SecondOrderPlant):
            records["state"][m, :6] = plant.state
            records["inertia"][m] = plant.inertia
            records["inverse_inertia"][m] = plant.inverse_inertia
        else:
            records["state"][m] = plant.state
            self.nine_dof = NineDofArrays(plant.model.brakes, *plant.model._arrays())

    def _servos(self, m: int, sc: Scenario) -> None:
        """The scenario's ``[servo]`` on all three channels, as :func:`hil.config.scenario.build_actuator`."""
        config = sc.servo
        if config is None:
            return
        self.members["actuator"]["servos"][m] = True
        self.members["actuator"]["physical_faults"][m] = config.fault_source == "physical"
        self.members["servo_channels"][m] = servo_channel(config)[0]

    @property
    def link_cmd(self) -> np.ndarray:
        """The commands in flight, ``(N, ring, 3)``."""
        return self.link_ring["command"]

    def _chunk_inputs(self, k0: int, k1: int) -> Chunk:
        n, dt = len(self.cases), self.dt
        steps = np.arange(k0, k1, dtype=np.int64)
        t = steps * dt
        arrivals = np.tile(steps, (n, 1))
        disturbance = np.zeros((n, k1 - k0, 3))
        for m in range(n):
            link = self.links[m]
            if link is not None:
                arrivals[m] = link.between(k0, k1)
            disturbance[m] = self.noise[m].samples(t)
        lag = int((arrivals - steps).max(initial=0))  # lost commands (-1) lag less than 0
        size = self.link_ring.shape[1]
        if lag + 2 > size:  # a command stays in flight longer than the ring holds
            self.link_ring = grown_ring(self.link_ring, max(lag + 2, 2 * size), k0)
        return Chunk(arrivals, disturbance)

    # -- running ------------------------------------------------------------------------------

    def run(
        self, chunk_steps: int = 1000, progress: Callable[[int, int], object] | None = None
    ) -> BatchResult:
        """Step every member to the end; ``progress(done_steps, steps)`` after each chunk."""
        if len(self.cases) < len(self.all_cases):
            return self._run_with_fallback(chunk_steps, progress)
        return self._run_compiled(chunk_steps, progress)

    def _run_compiled(self, chunk_steps: int, progress: Callable[[int, int], object] | None) -> BatchResult:
        n = len(self.cases)
        traces = np.zeros((n, self.steps) if self.record else (0, 0), TRACE)
        while self.k < self.steps:
            k1 = min(self.steps, self.k + chunk_steps)
            chunk = self._chunk_inputs(self.k, k1)
            _advance(
                self.k, self.dt, self.steps, self.plant_kind, self.nine_dof, self.members, self.faults,
                self.delay_buffer, self.link_ring, chunk, self.work, traces,
            )  # fmt: skip
            self.k = k1
            if progress is not None:
                progress(self.k, self.steps)
        sums = self.members["metric_sums"]
        metrics = [
            metrics_from_sums(c.scenario, c.controller, c.observer, sums[m], self.dt)
            for m, c in enumerate(self.cases)
        ]
        return BatchResult(self.cases, metrics, traces if self.record else None, self.dt)

    def _run_with_fallback(
        self, chunk_steps: int, progress: Callable[[int, int], object] | None
    ) -> BatchResult:
        """The compiled members in the batch, the user's laws in the scalar simulator, in order."""
        compiled_result = self._run_compiled(chunk_steps, progress) if self.cases else None
        scalar = [c for c in self.all_cases if not compiled(c)]
        started = time.perf_counter()
        results = [_simulate_or_fail(c) for c in scalar]
        wall = time.perf_counter() - started
        laws = sorted({c.controller for c in scalar})
        steps = len(scalar) * self.steps
        line = (
            f"batch: {', '.join(laws)} cannot be compiled: {len(scalar)} run(s) in the scalar simulator, "
            f"{steps} steps in {wall:.2f} s ({steps / max(wall, 1e-9):,.0f} steps/s)"
        )
        failures = [str(r) for r in results if isinstance(r, LawFailure)]
        if failures:
            line += f"; {len(failures)} of them failed (finite false, law_failure), first: {failures[0]}"
        fallback: dict[str, object] = {
            "line": line,
            "runs": len(scalar),
            "failed_runs": len(failures),
            "controllers": laws,
            "wall_s": wall,
            "steps_per_s": steps / wall if wall > 0 else None,
        }
        if self.log is not None:
            self.log(line)
        compiled_metrics = iter(compiled_result.metrics if compiled_result else [])
        held = compiled_result.traces if compiled_result is not None else None
        compiled_traces = iter(held if held is not None else [])
        scalar_results = iter(results)
        metrics, traces = [], []
        for case in self.all_cases:
            if compiled(case):
                metrics.append(next(compiled_metrics))
                if self.record:
                    traces.append(next(compiled_traces))
            else:
                result = next(scalar_results)
                if isinstance(result, LawFailure):  # that run's failure: the others go on
                    metrics.append(
                        failed_run_metrics(
                            case.scenario, case.controller, case.observer, result.kind, str(result)
                        )
                    )
                    if self.record:
                        traces.append(_lost_trace(self.steps))
                    continue
                metrics.append(compute_metrics(case.scenario, result))
                if self.record:
                    traces.append(_trace_of(result))
        if progress is not None and not self.cases:
            progress(self.steps, self.steps)
        stacked = np.stack(traces) if self.record else None
        return BatchResult(self.all_cases, metrics, stacked, self.dt, fallback)


def _simulate_or_fail(case: BatchCase) -> SimulationResult | LawFailure:
    """The scalar run of a user's law, or its law's failure (raising, a non-finite torque)."""
    try:
        return simulate_case(case)
    except LawFailure as exc:
        return exc


def _lost_trace(steps: int) -> np.ndarray:
    """The series of a run whose law failed: NaN throughout (nothing of it is kept)."""
    trace = np.zeros(steps, TRACE)
    for name in TRACE_SERIES:
        trace[name] = np.nan
    trace["law_bound"] = np.nan
    return trace


def _trace_of(result: SimulationResult) -> np.ndarray:
    """A scalar run's series as the batch's TRACE records (steps,)."""
    trace = np.zeros(len(result.time), TRACE)
    for name in TRACE_SERIES:
        trace[name] = getattr(result, name)
    trace["breached"] = result.breached
    trace["law_bound"] = result.law_bound
    return trace
