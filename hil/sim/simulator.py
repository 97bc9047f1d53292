"""In-process closed-loop simulator: fixed step, RK4 plant with the torque held over the step.

Per step ``k`` (``t_k = k h``):

1. the plant gives its measurement; the reference gives ``x1d`` and its derivatives;
2. the control stack (SMDO update, law, compensation) gives the commanded torque ``tau``;
3. the actuator delivers ``tau_c = eta tau_{k-N} + T'_e`` (fault model (6), delay of N steps);
4. the disturbance ``tau_d`` is drawn; the true lumped disturbance is
   ``D = tau_c - tau + tau_d`` (SPEC 3: ``(eta - 1) tau + T'_e + tau_d`` when N = 0);
5. the plant advances one RK4 step under ``tau_c + tau_d``.

On the 9-DOF plant, the true lumped disturbance is what the controller's second-order model (3)
does not explain: ``D = Ip dw/dt + w x (Ip w) - tau`` with the controller's ``Ip``, ``w`` the
measured attitude rate and ``dw/dt`` its central difference. It then includes the model mismatch
(aerodynamics, joint, substage) besides the faults and ``tau_d``.

A user's law (:mod:`hil.config.controllers`) runs in the same loop; one that raises or returns a
non-finite torque stops the run with a :class:`~hil.core.controllers.base.LawFailure` naming the
step.

Deterministic for a given scenario and seed. The lockstep and real-time benches step the same blocks.

Each block steps a compiled kernel over its parameter and state records, the same kernel the batch
simulator (:mod:`hil.sim.batch`) calls for each of its members: the reference (the TD step, SPEC 7,
:func:`hil.core.references.reference_sample`), the control stack
(:func:`hil.core.controllers.compiled.control_step`), the command link
(:func:`hil.sim.link.link_step`), the servos (:func:`hil.core.bldc.servo_delivery`), the fault model
(6) with its delay (:func:`hil.core.faults.faulty_delivery`) and the plant's RK4 step. The loop here
stays a loop over blocks, not the batch's N = 1: the real-time processes step the same blocks one
at a time in three processes, and the Python control laws (the readable reference) run in it too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from hil.config.scenario import ActuationStage, RunBlocks, Scenario, build_run
from hil.core.actuation import BRAKES
from hil.core.controllers.base import LawFailure
from hil.core.plants.nine_dof import NineDofPlant
from hil.core.plants.second_order import SecondOrderPlant


@dataclass
class SimulationResult:
    """Time series of one closed-loop run; arrays are (steps, 3) unless noted."""

    scenario: str
    controller: str
    observer: bool
    time: np.ndarray  # (steps,)
    attitude: np.ndarray
    rate: np.ndarray
    reference: np.ndarray
    reference_rate: np.ndarray
    commanded_torque: np.ndarray
    delivered_torque: np.ndarray
    disturbance_torque: np.ndarray
    lumped_disturbance: np.ndarray  # true D
    disturbance_estimate: np.ndarray  # D_hat (zeros without observer)
    law_bound: np.ndarray  # (steps,) the law's own prescribed bound (NaN if it has none)
    breached: np.ndarray  # (steps, 3) bool, the law's funnel clamped the error
    efficiency: np.ndarray  # eta per axis
    bias: np.ndarray  # T'_e per axis
    # the torque the [actuator] applied (hil.core.actuation; what the law and SMDO see); None: the command
    applied_torque: np.ndarray | None = None
    # (steps, 3) the brake deflections held over each step: left, right (0 to 1) and right - left; the
    # 9-DOF plant's own (trim without brake actuation), a second-order plant's brake stage's, else zeros
    brakes: np.ndarray | None = None

    @property
    def applied(self) -> np.ndarray:
        return self.commanded_torque if self.applied_torque is None else self.applied_torque

    @property
    def error(self) -> np.ndarray:
        return self.attitude - self.reference


def simulate_blocks(blocks: RunBlocks, steps: int, dt: float, scenario_name: str = "") -> SimulationResult:
    """Run the closed loop of :mod:`hil.sim.simulator` for ``steps`` fixed steps of ``dt``."""
    plant, control, actuator = blocks.plant, blocks.control, blocks.actuator
    reference, disturbance = blocks.reference, blocks.disturbance
    for block in (plant, control, actuator, reference, disturbance):
        block.reset()
    shape = (steps, 3)
    out = {
        name: np.zeros(shape)
        for name in (
            "attitude rate reference reference_rate commanded_torque delivered_torque "
            "disturbance_torque lumped_disturbance disturbance_estimate efficiency bias"
        ).split()
    }
    applied_torque = np.zeros(shape)
    brakes = np.zeros(shape)
    law_bound = np.full(steps, np.nan)
    breached = np.zeros(shape, dtype=bool)
    time = np.arange(steps) * dt
    schedule = actuator.schedule
    for k in range(steps):
        t = time[k]
        measurement = plant.measurement()
        ref = reference.sample(t)
        try:
            command = control.step(t, measurement, ref, dt)
        except LawFailure as exc:  # a user's law: say which, when and why, and stop the run
            raise LawFailure(exc.kind, f"at t = {t:.4g} s (step {k}): {exc}") from exc
        delivered = actuator.deliver(t, command.torque)
        applied = _applied(actuator, command.torque)
        brakes[k] = _brakes(actuator, plant)
        tau_d = disturbance.sample(t)
        efficiency, bias = schedule.at(t)
        out["attitude"][k] = measurement.attitude
        out["rate"][k] = measurement.attitude_rate
        out["reference"][k] = ref.attitude
        out["reference_rate"][k] = ref.rate
        out["commanded_torque"][k] = command.torque
        out["delivered_torque"][k] = delivered
        out["disturbance_torque"][k] = tau_d
        applied_torque[k] = applied
        out["lumped_disturbance"][k] = delivered - applied + tau_d
        out["disturbance_estimate"][k] = command.disturbance_estimate
        out["efficiency"][k] = efficiency
        out["bias"][k] = bias
        if command.bound is not None:
            law_bound[k] = command.bound[0]
            breached[k] = command.breached
        plant.step(delivered + tau_d, dt)
    if not isinstance(plant, SecondOrderPlant):
        out["lumped_disturbance"] = model_mismatch_disturbance(
            out["rate"], applied_torque, control.law.inertia, dt
        )
    return SimulationResult(
        scenario=scenario_name,
        controller=blocks.controller_name,
        observer=blocks.observer_enabled,
        time=time,
        law_bound=law_bound,
        breached=breached,
        applied_torque=applied_torque,
        brakes=brakes,
        **out,
    )


def _applied(actuator: object, command: np.ndarray) -> np.ndarray:
    """The torque an ``[actuator]`` stage applied (behind a command link too); the command without one."""
    for block in (actuator, getattr(actuator, "actuator", None)):
        if isinstance(block, ActuationStage):
            return block.applied
    return command


def _brakes(actuator: object, plant: object) -> tuple[float, float, float]:
    """The deflections held over this step (left, right, right - left): the plant server's
    ``brake_deflections``, from the in-process blocks."""
    if isinstance(plant, NineDofPlant):
        left, right = plant.brakes
        return left, right, right - left
    for block in (actuator, getattr(actuator, "actuator", None)):
        if isinstance(block, ActuationStage) and block.params[0]["kind"] == BRAKES:
            left, right = block.state[0]["brakes"]
            return left, right, right - left
    return 0.0, 0.0, 0.0


@njit(cache=True)
def mismatch_torque(inertia, rate, acceleration, torque, out) -> None:
    """``D = Ip dw/dt + w x (Ip w) - tau`` of one step into ``out``: what the controller's model (3)
    does not explain of the measured motion."""
    m0 = inertia[0, 0] * rate[0] + inertia[0, 1] * rate[1] + inertia[0, 2] * rate[2]
    m1 = inertia[1, 0] * rate[0] + inertia[1, 1] * rate[1] + inertia[1, 2] * rate[2]
    m2 = inertia[2, 0] * rate[0] + inertia[2, 1] * rate[1] + inertia[2, 2] * rate[2]
    gyro0 = rate[1] * m2 - rate[2] * m1
    gyro1 = rate[2] * m0 - rate[0] * m2
    gyro2 = rate[0] * m1 - rate[1] * m0
    for i in range(3):
        push = (
            inertia[i, 0] * acceleration[0]
            + inertia[i, 1] * acceleration[1]
            + inertia[i, 2] * acceleration[2]
        )
        gyro = gyro0 if i == 0 else (gyro1 if i == 1 else gyro2)
        out[i] = push + gyro - torque[i]


@njit(cache=True)
def _mismatch_series(inertia, rate, acceleration, torque, out) -> None:
    for k in range(rate.shape[0]):
        mismatch_torque(inertia, rate[k], acceleration[k], torque[k], out[k])


def model_mismatch_disturbance(rate: np.ndarray, torque: np.ndarray, inertia: np.ndarray, dt: float):
    """``D = Ip dw/dt + w x (Ip w) - tau`` per step (rows), ``dw/dt`` by central differences
    (one-sided at the ends, as ``np.gradient``)."""
    rate = np.ascontiguousarray(rate, dtype=float)
    if len(rate) < 2:
        return np.zeros_like(rate)
    out = np.empty_like(rate)
    acceleration = np.gradient(rate, dt, axis=0)
    _mismatch_series(
        np.ascontiguousarray(inertia, dtype=float),
        rate,
        acceleration,
        np.ascontiguousarray(torque, dtype=float),
        out,
    )
    return out


def simulate(scenario: Scenario, controller: str, observer: bool) -> SimulationResult:
    """Build and run one (controller, observer) case of a scenario."""
    blocks = build_run(scenario, controller, observer)
    return simulate_blocks(blocks, scenario.steps, scenario.scenario.step_s, scenario.scenario.name)
