"""Scenarios as data: one TOML file per experiment of SPEC section 8, in ``hil/scenarios/``.

A scenario fixes the plant, reference, faults, disturbance, gains and which controllers run, with
and without the SMDO. :func:`load_scenario` checks it (errors name file, field, reason) and
:func:`build_run` turns one (controller, observer on/off) case into the blocks the simulator
steps. Readings of SPEC section 9 (E3, E4) are written in the files as comments.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, Literal, Protocol

import numpy as np
from annotated_types import Ge, Gt, Interval, Len
from pydantic import ConfigDict, Field

from hil import AXES
from hil.config.controllers import ControllerTable, anchored, anchored_table, resolve_controller
from hil.config.limits import MAX_DURATION_S, MAX_STEPS, MAX_TORQUE_NM
from hil.config.loading import PACKAGE_DIR, ConfigError, FieldError, data_file, load
from hil.config.parameters import load_parameter_set, trim_state
from hil.core.actuation import (
    BRAKES,
    Actuation,
    actuation_parameters,
    actuation_step,
    brake_effectiveness,
    initial_actuation_state,
)
from hil.core.bldc import ServoActuator, ServoBank, ServoConfig
from hil.core.controllers import (
    CONTROLLERS,
    BsmcGains,
    Controller,
    ControlStack,
    FpbsmcGains,
    PbcGains,
    SmcGains,
)
from hil.core.controllers.base import ControllerSetup, ControlStackLike
from hil.core.controllers.compiled import CompiledStack
from hil.core.disturbances import NoDisturbance, WhiteNoiseTorque
from hil.core.faults import FaultSchedule, FaultSegment, FaultyActuator
from hil.core.observer import ObserverGains, SlidingModeDisturbanceObserver
from hil.core.plants.nine_dof import NineDofModel, NineDofOptions, NineDofPlant
from hil.core.plants.second_order import SecondOrderPlant
from hil.core.references import (
    ChirpReference,
    ReferenceSample,
    SinusoidReference,
    TrackingDifferentiatorStep,
)

SCENARIO_DIR = PACKAGE_DIR / "scenarios"

_STRICT = ConfigDict(extra="forbid", strict=True)
Axis = Literal["roll", "pitch", "yaw"]
# A paper's law (fpbsmc, smc, bsmc, pbc), a user's law (package.module:ClassName), a registered short
# name or the scenario's [controller] name: checked by hil.config.controllers.resolve_controller.
ControllerName = Annotated[str, Len(1, 200)]
Vector3 = Annotated[list[float], Len(3, 3)]
Duration = Annotated[float, Interval(gt=0, le=MAX_DURATION_S)]  # s; at most an hour (hil/config/limits.py)


def step_count_problem(duration_s: float, step_s: float) -> str | None:
    """Why ``duration_s`` at steps of ``step_s`` is not a run: shorter than one step, or more than
    :data:`MAX_STEPS` steps; ``None`` when it is one."""
    steps = duration_s / step_s
    if steps < 0.5:  # Scenario.steps rounds: it would run no step at all
        return f"{duration_s:g} s is shorter than one step ({step_s:g} s): the run would do nothing"
    if steps <= MAX_STEPS:
        return None
    return (
        f"{duration_s:g} s at a step of {step_s:g} s is {steps:,.0f} steps; "
        f"a run has at most {MAX_STEPS:,} (hil/config/limits.py)"
    )


PositiveVector3 = Annotated[list[Annotated[float, Gt(0)]], Len(3, 3)]


@dataclass(frozen=True)
class ScenarioInfo:
    __pydantic_config__ = _STRICT
    name: str
    experiment: str  # e.g. "IV-B2"
    title: str
    duration_s: Duration
    step_s: Annotated[float, Interval(gt=0, le=0.1)] = 0.001
    seed: Annotated[int, Ge(0)] = 1
    # E4: the paper's plots show one channel. The reference, faults and noise act on these axes;
    # the others are regulated to zero.
    axes: Annotated[list[Axis], Len(1, 3)] = field(default_factory=lambda: ["yaw"])
    controllers: Annotated[list[ControllerName], Len(1, 16)] = field(default_factory=lambda: ["fpbsmc"])
    observer: Annotated[list[bool], Len(1, 2)] = field(default_factory=lambda: [True])
    compensation: Literal["corrected", "printed"] = "corrected"  # E1
    torque_limit_Nm: Annotated[float, Gt(0)] | None = None  # E4: none given; None = unlimited
    actuation_delay_steps: Annotated[int, Ge(0)] = 0
    # "all": the controller's torque acts on roll, pitch and yaw (the paper's form). "tracked": only
    # on `axes`, the others get zero torque (the 9-DOF canopy trims in pitch by itself; holding its
    # pitch at zero would fight the pendulum).
    control_axes: Literal["all", "tracked"] = "all"
    # Every law with its SMDO: "compiled" (numba, hil/core/controllers/compiled.py) or "reference" (the
    # Python stack it is tested against, tests/test_compiled_controller.py).
    implementation: Literal["compiled", "reference"] = "compiled"
    quick_duration_s: Duration | None = None  # used by `hil paper --quick`

    def __post_init__(self) -> None:
        for name in ("duration_s", "quick_duration_s"):
            value = getattr(self, name)
            problem = None if value is None else step_count_problem(value, self.step_s)
            if problem:
                raise FieldError(name, problem)


@dataclass(frozen=True)
class PlantConfig:
    __pydantic_config__ = _STRICT
    model: Literal["second_order", "nine_dof"] = "second_order"
    parameter_set: str = "heavy"
    nine_dof: NineDofOptions = NineDofOptions()  # wind, gust, brakes, panels (9-DOF only)
    # Ip of the second-order plant: from the parameter set's effective parafoil inertia unless given.
    inertia_kg_m2: PositiveVector3 | None = None
    initial_attitude_rad: Vector3 = field(default_factory=lambda: [0.0, 0.0, 0.0])
    initial_rate_rad_s: Vector3 = field(default_factory=lambda: [0.0, 0.0, 0.0])
    # The controller's Ip = controller_inertia_scale * plant Ip (1 = exact model).
    controller_inertia_scale: Annotated[float, Gt(0)] = 1.0

    def __post_init__(self) -> None:  # the start must lie inside the plant's envelope (docs/integrity.md)
        from hil.core.plausibility import ENVELOPE

        for name, values, bound in (
            ("initial_attitude_rad", self.initial_attitude_rad, ENVELOPE.attitude_rad),
            ("initial_rate_rad_s", self.initial_rate_rad_s, ENVELOPE.rate_rad_s),
        ):
            if max(abs(v) for v in values) > bound:
                raise FieldError(name, f"{list(values)} is outside the plant's envelope (|x| <= {bound:g})")


@dataclass(frozen=True)
class StepReference:
    __pydantic_config__ = _STRICT
    kind: Literal["td_step"]
    final_rad: float
    start_s: Annotated[float, Ge(0)] = 0.0
    speed_factor: Annotated[float, Gt(0)] = 20.0  # r
    filter_steps: Annotated[float, Gt(0)] = 5.0  # h0 = filter_steps * h


@dataclass(frozen=True)
class SinusoidConfig:
    __pydantic_config__ = _STRICT
    kind: Literal["sinusoid"]
    amplitude_rad: float
    frequency_rad_s: float
    phase_rad: float = 0.0
    offset_rad: float = 0.0


@dataclass(frozen=True)
class ChirpConfig:
    __pydantic_config__ = _STRICT
    kind: Literal["chirp"]
    amplitude_start_rad: float
    amplitude_end_rad: float
    frequency_start_rad_s: Annotated[float, Ge(0)]
    frequency_end_rad_s: Annotated[float, Ge(0)]
    sweep_s: Annotated[float, Gt(0)]


@dataclass(frozen=True)
class DisturbanceConfig:
    __pydantic_config__ = _STRICT
    kind: Literal["none", "white_noise"] = "none"
    std_Nm: Annotated[float, Interval(ge=0, le=MAX_TORQUE_NM)] = 0.0  # hil/config/limits.py
    sample_time_s: Annotated[float, Gt(0)] = 0.001


@dataclass(frozen=True)
class Gains:
    __pydantic_config__ = _STRICT
    fpbsmc: FpbsmcGains = FpbsmcGains()
    smc: SmcGains = SmcGains()
    bsmc: BsmcGains = BsmcGains()
    pbc: PbcGains = PbcGains()
    smdo: ObserverGains = ObserverGains()


@dataclass(frozen=True)
class MetricsConfig:
    __pydantic_config__ = _STRICT
    # The band a response must stay inside to count as settled; default: the FPBSMC's F_Tf.
    settle_band_rad: Annotated[float, Gt(0)] | None = None
    final_window_s: Annotated[float, Gt(0)] = 1.0


@dataclass(frozen=True)
class ModelCheckConfig:
    """IV-A1 (Fig. 5): one open-loop torque input to both plant models, yaw compared.

    ``torque_profile`` rows are ``[start_s, roll_Nm, pitch_Nm, yaw_Nm]``: the torque is held from
    each start time to the next. ``consistent_fraction``: the yaw outputs count as consistent when
    the RMS difference is at most this fraction of the second-order model's peak |yaw - yaw(0)|.
    """

    __pydantic_config__ = _STRICT
    torque_profile: Annotated[list[Annotated[list[float], Len(4, 4)]], Len(1, 1000)]
    consistent_fraction: Annotated[float, Gt(0)] = 0.1


@dataclass(frozen=True)
class ActuatorConfig:
    """``[actuator]``: what the command becomes before the plant (:mod:`hil.core.actuation`).

    ``ideal``: the paper's unlimited torque. ``limited``: a torque clipped to ``torque_limit_Nm`` and
    slewed at ``torque_rate_Nm_s`` (defaults: the parameter set's brake envelope at trim).
    ``brakes``: the torque allocated to the left and right brakes of the parameter set's
    ``[brakes]`` chain, the moment made by the canopy."""

    __pydantic_config__ = _STRICT
    kind: Actuation = "ideal"
    torque_limit_Nm: Annotated[float, Gt(0)] | None = None
    torque_rate_Nm_s: Annotated[float, Gt(0)] | None = None

    def __post_init__(self) -> None:
        # a field the kind does not use would be ignored silently: refuse it
        where = (
            " (the brakes' limits are the parameter set's [brakes] chain)" if self.kind == "brakes" else ""
        )
        for name in ("torque_limit_Nm", "torque_rate_Nm_s"):
            if self.kind != "limited" and getattr(self, name) is not None:
                raise FieldError(
                    name, f"applies only to kind = 'limited'; kind = {self.kind!r} does not use it{where}"
                )


@dataclass(frozen=True)
class Scenario:
    __pydantic_config__ = _STRICT
    scenario: ScenarioInfo
    reference: Annotated[StepReference | SinusoidConfig | ChirpConfig, Field(discriminator="kind")]
    plant: PlantConfig = PlantConfig()
    disturbance: DisturbanceConfig = DisturbanceConfig()
    faults: list[FaultSegment] = field(default_factory=list)
    gains: Gains = Gains()
    metrics: MetricsConfig = MetricsConfig()
    model_check: ModelCheckConfig | None = None
    # Servo dynamics between command and plant (BLDC emulator, paper (4)-(5), Fig. 2); None = the
    # ideal actuator of the paper's simulations (fault model (6) only). One config for all channels.
    servo: ServoConfig | None = None
    # A user's law and its parameters (hil.config.controllers, docs/controllers.md).
    controller: ControllerTable | None = None
    actuator: ActuatorConfig = ActuatorConfig()
    source_path: str = ""

    @property
    def axes_mask(self) -> np.ndarray:
        return np.array([1.0 if axis in self.scenario.axes else 0.0 for axis in AXES])

    @property
    def steps(self) -> int:
        return int(round(self.scenario.duration_s / self.scenario.step_s))

    def plant_inertia(self) -> np.ndarray:
        if self.plant.inertia_kg_m2 is not None:
            return np.diag(self.plant.inertia_kg_m2)
        return load_parameter_set(self.plant.parameter_set).effective_parafoil_inertia()

    def with_duration(self, duration_s: float) -> Scenario:
        """This scenario for ``duration_s`` instead (at most an hour, and :data:`MAX_STEPS` steps)."""
        if not 0 < duration_s <= MAX_DURATION_S:  # also refuses NaN
            raise ConfigError(
                self.source_path,
                "scenario.duration_s",
                f"{duration_s:g} s: must be in (0, {MAX_DURATION_S:g}] s",
            )
        problem = step_count_problem(duration_s, self.scenario.step_s)
        if problem:
            raise ConfigError(self.source_path, "scenario.duration_s", problem)
        return replace(self, scenario=replace(self.scenario, duration_s=duration_s))

    def with_seed(self, seed: int) -> Scenario:
        return replace(self, scenario=replace(self.scenario, seed=seed))

    def with_actuation(self, kind: Actuation, torque_limit_Nm: float | None = None) -> Scenario:
        """The scenario under another actuation (``ideal``, ``limited``, ``brakes``); a torque limit and
        rate carry over only to ``limited``, the one kind that uses them."""
        if kind != "limited":
            return replace(self, actuator=ActuatorConfig(kind))
        limit = self.actuator.torque_limit_Nm if torque_limit_Nm is None else torque_limit_Nm
        return replace(self, actuator=replace(self.actuator, kind=kind, torque_limit_Nm=limit))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load ``hil/scenarios/NAME.toml`` or a path; every error names the file and field."""
    path = data_file(name_or_path, SCENARIO_DIR)
    scenario = load(path, Scenario)
    here = path.parent  # a law named as file.py:Class is found from the scenario's directory
    scenario = replace(
        scenario,
        source_path=str(path),
        scenario=replace(
            scenario.scenario, controllers=[anchored(c, here) for c in scenario.scenario.controllers]
        ),
        controller=anchored_table(scenario.controller, here),
    )
    if scenario.plant.inertia_kg_m2 is None or scenario.actuator.kind != "ideal":
        try:
            params = load_parameter_set(scenario.plant.parameter_set)
        except ConfigError as exc:
            raise ConfigError(path, "plant.parameter_set", f"cannot load parameter set: {exc}") from None
        if scenario.actuator.kind != "ideal" and params.brakes is None:
            raise ConfigError(
                path, "actuator.kind", f"{scenario.actuator.kind!r} needs a [brakes] chain in parameter set "
                f"{scenario.plant.parameter_set!r}, which has none",
            )  # fmt: skip
    for i, name in enumerate(scenario.scenario.controllers):
        resolve_controller(name, scenario.controller, str(path), f"scenario.controllers.{i}")
    if scenario.controller is not None:
        resolve_controller(scenario.controller.label, scenario.controller, str(path))
    return scenario


def available_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml") if not p.stem.startswith("_"))


# --- building the blocks of one run ------------------------------------------------------------


class Reference(Protocol):
    """A reference block: the desired attitude and its first two derivatives at ``t``."""

    def reset(self) -> None: ...

    def sample(self, t: float) -> ReferenceSample: ...


class Disturbance(Protocol):
    """A disturbance block: the torque ``tau_d`` on the parafoil at ``t``."""

    def reset(self) -> None: ...

    def sample(self, t: float) -> np.ndarray: ...


class Actuator(Protocol):
    """An actuator block: the fault model (6), alone or behind servos or a delayed link."""

    @property
    def schedule(self) -> FaultSchedule: ...

    def reset(self) -> None: ...

    def deliver(self, t: float, commanded: np.ndarray) -> np.ndarray: ...


@dataclass
class RunBlocks:
    """Everything the closed loop steps for one (controller, observer) case of a scenario."""

    plant: SecondOrderPlant | NineDofPlant
    control: ControlStackLike
    actuator: Actuator
    reference: Reference
    disturbance: Disturbance
    controller_name: str
    observer_enabled: bool


def build_reference(scenario: Scenario) -> TrackingDifferentiatorStep | SinusoidReference | ChirpReference:
    ref, mask, h = scenario.reference, scenario.axes_mask, scenario.scenario.step_s
    if isinstance(ref, StepReference):
        return TrackingDifferentiatorStep(
            ref.final_rad, h, mask, ref.speed_factor, ref.filter_steps, ref.start_s
        )
    if isinstance(ref, SinusoidConfig):
        return SinusoidReference(ref.amplitude_rad, ref.frequency_rad_s, ref.phase_rad, ref.offset_rad, mask)
    return ChirpReference(
        ref.amplitude_start_rad,
        ref.amplitude_end_rad,
        ref.frequency_start_rad_s,
        ref.frequency_end_rad_s,
        ref.sweep_s,
        mask,
    )


def build_disturbance(scenario: Scenario) -> WhiteNoiseTorque | NoDisturbance:
    d = scenario.disturbance
    if d.kind == "white_noise" and d.std_Nm > 0:
        return WhiteNoiseTorque(d.std_Nm, d.sample_time_s, scenario.scenario.seed, scenario.axes_mask)
    return NoDisturbance()


def build_fault_schedule(scenario: Scenario) -> FaultSchedule:
    return FaultSchedule(tuple(scenario.faults), scenario.axes_mask)


def build_control(scenario: Scenario, controller: str, observer_enabled: bool) -> ControlStackLike:
    """The controller side of a run: law, optional SMDO, compensation form, torque limit.

    A user's law (:mod:`hil.config.controllers`) always runs in the Python :class:`ControlStack`.
    """
    choice = resolve_controller(controller, scenario.controller, scenario.source_path or "<scenario>")
    inertia = scenario.plant_inertia() * scenario.plant.controller_inertia_scale
    mask = scenario.axes_mask if scenario.scenario.control_axes == "tracked" else None
    h = scenario.scenario.step_s  # the SMDO integrates a gap of several steps in steps of h
    observer = SlidingModeDisturbanceObserver(scenario.gains.smdo, inertia, h) if observer_enabled else None
    if not choice.builtin:
        setup = ControllerSetup(inertia, h, scenario.axes_mask)
        return ControlStack(
            choice.build(setup),
            observer,
            scenario.scenario.compensation,
            scenario.scenario.torque_limit_Nm,
            output_mask=mask,
        )
    if scenario.scenario.implementation == "compiled":
        return CompiledStack(
            controller,
            getattr(scenario.gains, controller),
            inertia,
            scenario.gains.smdo if observer_enabled else None,
            scenario.scenario.compensation,
            scenario.scenario.torque_limit_Nm,
            mask,
            h,
        )
    law: Controller = CONTROLLERS[controller](getattr(scenario.gains, controller), inertia)
    return ControlStack(
        law, observer, scenario.scenario.compensation, scenario.scenario.torque_limit_Nm, output_mask=mask
    )


def build_plant(scenario: Scenario, model: str | None = None) -> NineDofPlant | SecondOrderPlant:
    """The scenario's plant (or ``model`` instead): second-order (3) or the 9-DOF model (1)."""
    model = model or scenario.plant.model
    if model == "nine_dof":
        params = load_parameter_set(scenario.plant.parameter_set)
        options = scenario.plant.nine_dof
        return NineDofPlant(
            NineDofModel(params, options),
            trim_state(scenario.plant.parameter_set, options),
            np.asarray(scenario.plant.initial_attitude_rad),
        )
    return SecondOrderPlant(
        scenario.plant_inertia(),
        np.asarray(scenario.plant.initial_attitude_rad),
        np.asarray(scenario.plant.initial_rate_rad_s),
    )


def build_actuator(
    scenario: Scenario, servo: ServoConfig | Literal["scenario"] | None = "scenario"
) -> FaultyActuator | ServoActuator:
    """The actuator block: fault model (6) with the delay, behind the servos when there are any.

    ``servo="scenario"`` uses the scenario's ``[servo]``; ``None`` forces the ideal actuator.
    """
    faulty = FaultyActuator(build_fault_schedule(scenario), scenario.scenario.actuation_delay_steps)
    config = scenario.servo if servo == "scenario" else servo
    if config is None:
        return faulty
    return ServoActuator(ServoBank((config, config, config)), faulty, scenario.scenario.step_s)


def trim_effectiveness(scenario: Scenario) -> np.ndarray:
    """``B`` (3 x 2) of the brakes at the 9-DOF trim of the scenario's parameter set and options."""
    params, options = load_parameter_set(scenario.plant.parameter_set), scenario.plant.nine_dof
    model = NineDofModel(params, options)
    out = np.zeros((3, 2))
    x = trim_state(scenario.plant.parameter_set, options)
    brake_effectiveness(0.0, x, model.brakes, model.record[()], model.panels, out)
    return out


def build_actuation(scenario: Scenario) -> np.ndarray:
    """The ``ACTUATION`` record (one-element array) of the scenario's ``[actuator]``."""
    config = scenario.actuator
    if config.kind == "ideal":
        return actuation_parameters("ideal", weights=scenario.axes_mask)
    chain = load_parameter_set(scenario.plant.parameter_set).brakes
    local = scenario.plant.model == "nine_dof"
    trim_brakes = np.array(scenario.plant.nine_dof.brakes)
    return actuation_parameters(
        config.kind, chain, trim_effectiveness(scenario), trim_brakes, scenario.axes_mask, local,
        config.torque_limit_Nm, config.torque_rate_Nm_s,
    )  # fmt: skip


class ActuationStage:
    """The ``[actuator]`` between the law and the command link (:mod:`hil.core.actuation`): the torque
    the actuation applies is what the law and its SMDO see next step (the stack's ``previous_torque``);
    it then passes the link, the servos and the fault model (6) of ``inner``. Under ``brakes`` the
    plant receives the deflections and makes the applied torque with its own aerodynamics (9-DOF),
    or receives the trim effectiveness's torque (second order)."""

    def __init__(
        self,
        inner: Actuator,
        params: np.ndarray,
        plant: SecondOrderPlant | NineDofPlant,
        control: ControlStackLike,
        step_s: float,
    ) -> None:
        self.inner, self.params, self.plant, self.control = inner, params, plant, control
        self.step_s = step_s
        self.applied = np.zeros(3)
        self.reset()

    @property
    def schedule(self) -> FaultSchedule:
        return self.inner.schedule

    def reset(self) -> None:
        self.inner.reset()
        self.state = initial_actuation_state(self.params)

    def deliver(self, t: float, commanded: np.ndarray) -> np.ndarray:
        p, st, plant = self.params[0], self.state[0], self.plant
        brakes = p["kind"] == BRAKES
        if brakes and p["local"] and isinstance(plant, NineDofPlant):
            m = plant.model
            brake_effectiveness(
                plant.time, plant.state, st["brakes"], m.record[()], m.panels, st["effectiveness"]
            )
        actuation_step(p, st, np.asarray(commanded, float), self.step_s, self.applied)
        feed_back(self.control, self.applied)
        delivered = self.inner.deliver(t, self.applied)
        if brakes and isinstance(plant, NineDofPlant):
            plant.actuate(st["brakes"], self.applied)
        return delivered


class PlantActuation:
    """The ``[actuator]`` where the plant receives its torque (the real-time and lockstep plant): the
    received torque becomes the model's input. ``ideal``: unchanged. ``limited``: clipped and slewed.
    ``brakes``: allocated to the brakes at the plant's state; the 9-DOF then makes the moment with its
    aerodynamics, the second-order plant receives the trim effectiveness's torque. There the servos
    and faults (servo bridge) act before the allocation, and the law is not told what was applied."""

    def __init__(self, scenario: Scenario, plant: SecondOrderPlant | NineDofPlant, step_s: float) -> None:
        self.params, self.plant, self.step_s = build_actuation(scenario), plant, step_s
        self.kind = scenario.actuator.kind
        self.applied = np.zeros(3)
        self.reset()

    def reset(self) -> None:
        self.state = initial_actuation_state(self.params)

    def torque(self, received: np.ndarray) -> np.ndarray:
        """The torque to step the plant with (before ``tau_d``), the brakes set on a 9-DOF."""
        if self.kind == "ideal":
            return received
        p, st, plant = self.params[0], self.state[0], self.plant
        nine_dof = plant if p["kind"] == BRAKES and isinstance(plant, NineDofPlant) else None
        if nine_dof is not None and p["local"]:
            m = nine_dof.model
            brake_effectiveness(
                nine_dof.time, nine_dof.state, st["brakes"], m.record[()], m.panels, st["effectiveness"]
            )
        actuation_step(p, st, np.asarray(received, float), self.step_s, self.applied)
        if nine_dof is not None:
            nine_dof.actuate(st["brakes"], self.applied)  # the canopy makes all of it
        return self.applied.copy()


def feed_back(control: ControlStackLike, applied: np.ndarray) -> None:
    """The applied torque into the stack's memory of its last torque (what the SMDO (9) uses)."""
    if isinstance(control, CompiledStack):
        control.state[0]["previous_torque"] = applied
    elif isinstance(control, ControlStack):
        control._previous_torque = applied.copy()


def build_run(scenario: Scenario, controller: str, observer_enabled: bool) -> RunBlocks:
    plant = build_plant(scenario)
    control = build_control(scenario, controller, observer_enabled)
    actuator: Actuator = build_actuator(scenario)
    if scenario.actuator.kind != "ideal":
        actuator = ActuationStage(
            actuator, build_actuation(scenario), plant, control, scenario.scenario.step_s
        )
    return RunBlocks(
        plant=plant,
        control=control,
        actuator=actuator,
        reference=build_reference(scenario),
        disturbance=build_disturbance(scenario),
        controller_name=controller,
        observer_enabled=observer_enabled,
    )


def cases(scenario: Scenario) -> list[tuple[str, bool]]:
    """Every (controller, observer on/off) case the scenario asks for."""
    return [(c, o) for c in scenario.scenario.controllers for o in scenario.scenario.observer]
