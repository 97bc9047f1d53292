"""The controller step interface and the control stack (law + optional SMDO + compensation).

Every law maps ``(t, measurement, reference)`` to the torque of its equation *without* observer
compensation; :class:`ControlStack` subtracts the SMDO estimate. E1 (SPEC 9): the corrected
compensation subtracts ``D_hat`` (a torque); the printed form of (45)/(53) subtracts
``Ip^-1 D_hat``, kept selectable for comparison.

A user's law (docs/controllers.md) is a :class:`UserController`: built from a
:class:`ControllerSetup` (and its own ``Parameters``), stepped with ``(t, measurement, reference,
dt)``, reset explicitly. :class:`PluginLaw` makes it a :class:`Controller`, so it runs in the same
:class:`ControlStack` (SMDO on or off, compensation, mask, limit) as the paper's laws.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Generic, Literal, Protocol, TypeVar, cast

import numpy as np

from hil.core.observer import SlidingModeDisturbanceObserver
from hil.core.performance import BreachPolicy, Funnel, Performance
from hil.core.plants.base import Measurement
from hil.core.references import ReferenceSample
from hil.core.vectors import cross

Compensation = Literal["corrected", "printed"]


@dataclass
class ControlOutput:
    """Commanded torque and what a user wants to see beside it."""

    torque: np.ndarray
    disturbance_estimate: np.ndarray = field(default_factory=lambda: np.zeros(3))  # set by the stack
    bound: np.ndarray | None = None  # the law's prescribed bound per axis, if it has one
    breached: np.ndarray | None = None  # per axis, True where the funnel clamped the error
    diagnostics: dict[str, np.ndarray] = field(default_factory=dict)


class Controller(Protocol):
    """A control law: explicit state (reset), one evaluation per control step."""

    inertia: np.ndarray

    def reset(self) -> None: ...

    def compute(self, t: float, measurement: Measurement, reference: ReferenceSample) -> ControlOutput: ...


@dataclass(frozen=True)
class ControllerSetup:
    """What a user's law is built with: what a real controller on this vehicle would know.

    ``inertia``: the controller's model ``Ip`` of (3) (the plant's, times the scenario's
    ``controller_inertia_scale``), the same matrix the paper's laws get. ``step_s``: the control
    step ``h``. ``axes_mask``: 1 on the tracked axes (the reference moves only there).
    """

    inertia: np.ndarray
    step_s: float
    axes_mask: np.ndarray


class UserController(Protocol):
    """A user's control law (docs/controllers.md), after python-control's and Drake's systems:
    explicit state, one call per control step.

    The class is built as ``Law(setup)`` or, when it declares a ``Parameters`` dataclass, as
    ``Law(setup, parameters)`` with the scenario's ``[controller.parameters]`` checked against it.

    ``step`` reads what the paper's laws read and nothing a real controller could not measure:
    the measured attitude ``x1`` and rate ``x2`` (``measurement``), the reference ``x1d`` with its
    first two derivatives (``reference``), the time ``t`` and the time since the previous step
    ``dt`` (``h``, or ``n h`` across a gap of lost states in real time). It returns the torque
    (3,) in N m, before the SMDO's compensation, either as an array or as a :class:`ControlOutput`
    with a ``bound`` (3,) and ``diagnostics`` that the logs and the viewer show. When the SMDO is
    on, the stack subtracts its estimate ``D_hat`` from that torque (E1), as for the paper's laws.
    """

    def reset(self) -> None: ...

    def step(
        self, t: float, measurement: Measurement, reference: ReferenceSample, dt: float
    ) -> ControlOutput | np.ndarray: ...


def _read_only(values: np.ndarray) -> np.ndarray:
    out = np.array(values, dtype=float)
    out.setflags(write=False)
    return out


class LawFailure(RuntimeError):
    """A control law raised, or returned something other than a finite torque (3,).

    ``kind`` is the event kind of :mod:`hil.realtime.health`: ``law_error`` or ``command_nonfinite``.
    """

    def __init__(self, kind: str, message: str) -> None:
        self.kind = kind
        super().__init__(message)

    def __reduce__(self) -> tuple[type[LawFailure], tuple[str, str]]:  # it crosses process pools
        return (LawFailure, (self.kind, str(self)))


class Interrupts:
    """Whether this process was sent SIGINT (a Ctrl-C): set by :func:`on_sigint`, the handler the
    command line and the controller client install. A KeyboardInterrupt that a user's law raises
    itself is then told from a Ctrl-C: the first is the law's failure, the second ends the process."""

    seen = False


def on_sigint(signum: int, frame: object) -> None:
    """SIGINT's handler: note it (:class:`Interrupts`), then interrupt as Python's default does."""
    Interrupts.seen = True
    raise KeyboardInterrupt


def law_exit(exc: BaseException) -> bool:
    """A ``BaseException`` out of a user's code that is the law's failure, not the process's end:
    SystemExit (an ``exit()`` in the law), GeneratorExit, or a KeyboardInterrupt no SIGINT sent."""
    if isinstance(exc, KeyboardInterrupt):
        return not Interrupts.seen
    return isinstance(exc, SystemExit | GeneratorExit)


def checked_output(out: ControlOutput, name: str) -> ControlOutput:
    """The law's bound and breached flags checked as :class:`PluginLaw` checks its torque: each
    ``None`` or three real numbers per axis; anything else is the law's failure (``law_error``),
    never a crash (the bound goes into the COMMAND payload, (3,) per field)."""
    for name_of in ("bound", "breached"):
        value = getattr(out, name_of)
        if value is None or (isinstance(value, np.ndarray) and value.shape == (3,)):
            continue  # the built-in laws' (no cost per step)
        try:
            given = np.asarray(value, dtype=float)
        except (ValueError, TypeError) as exc:
            raise LawFailure("law_error", f"{name} returned a {name_of} that is no array: {exc}") from None
        if given.shape != (3,):
            raise LawFailure("law_error", f"{name} returned a {name_of} of shape {given.shape}, not (3,)")
    return out


class PluginLaw:
    """A :class:`UserController` as a :class:`Controller`: the stack's law for a user's class.

    ``dt`` is the time since the law's previous evaluation (``setup.step_s`` after a reset), so a
    gap of ``n`` steps gives ``n h``. A law that raises (an ``exit()`` or its own KeyboardInterrupt
    included, :func:`law_exit`), or returns anything but a finite (3,) torque and a (3,) bound,
    becomes a :class:`LawFailure` naming the law: never a torque on the plant.
    """

    def __init__(self, name: str, law: UserController, setup: ControllerSetup) -> None:
        self.name = name
        self.user_law = law
        self.setup = setup
        self.inertia = np.asarray(setup.inertia, dtype=float)
        self._last_t: float | None = None

    def reset(self) -> None:
        self._last_t = None
        try:
            self.user_law.reset()
        except BaseException as exc:
            if not law_exit(exc):
                raise
            raise LawFailure("law_error", f"{self.name} raised {type(exc).__name__} in reset: {exc}") from exc

    def compute(self, t: float, measurement: Measurement, reference: ReferenceSample) -> ControlOutput:
        dt = self.setup.step_s if self._last_t is None else t - self._last_t
        self._last_t = t
        seen = Measurement(_read_only(measurement.attitude), _read_only(measurement.attitude_rate))
        wanted = ReferenceSample(
            _read_only(reference.attitude), _read_only(reference.rate), _read_only(reference.acceleration)
        )
        try:  # the law reads copies it cannot write: the logs and the loop keep what was measured
            out = self.user_law.step(t, seen, wanted, dt)
        except Exception as exc:  # the user's code: any exception is the law's failure
            raise LawFailure("law_error", f"{self.name} raised {type(exc).__name__}: {exc}") from exc
        except BaseException as exc:  # an exit() in the law, its own KeyboardInterrupt: its failure too
            if not law_exit(exc):
                raise
            raise LawFailure("law_error", f"{self.name} raised {type(exc).__name__}: {exc}") from exc
        output = checked_output(out if isinstance(out, ControlOutput) else ControlOutput(out), self.name)
        try:
            given = np.asarray(output.torque)
        except (ValueError, TypeError) as exc:  # a ragged sequence is no array
            raise LawFailure("law_error", f"{self.name} returned a torque that is no array: {exc}") from None
        if given.dtype.kind not in "iuf" or _has_bool(output.torque):
            shown = f"{type(output.torque).__name__} {output.torque!r}"[:80]
            raise LawFailure("law_error", f"{self.name} returned {shown}, not a torque of real numbers")
        torque = given.astype(float)
        if torque.shape != (3,):
            raise LawFailure("law_error", f"{self.name} returned a torque of shape {torque.shape}, not (3,)")
        if not np.isfinite(torque).all():
            raise LawFailure("command_nonfinite", f"{self.name} returned a non-finite torque {torque}")
        output.torque = torque.copy()
        return output


def _has_bool(values: object) -> bool:
    """A sequence holding a boolean (which NumPy would read as 0 or 1 in an array of numbers)."""
    return isinstance(values, list | tuple) and any(isinstance(v, bool | np.bool_) for v in values)


class PerformanceGains(Protocol):
    """Gains that define a performance function, with the settings of its funnel (FPBSMC, PBC)."""

    @property
    def performance(self) -> Performance: ...
    @property
    def sigma(self) -> float: ...
    @property
    def breach_margin(self) -> float: ...
    @property
    def breach_policy(self) -> BreachPolicy: ...


GainsT = TypeVar("GainsT", covariant=True)  # gains are frozen: read only


class TrackingLaw(Generic[GainsT]):
    """Shell shared by the four laws: gains, the controller's ``Ip``, a funnel when the gains
    define a performance function, and the tracking error ``e = x1 - x1d`` with its rate.

    A subclass implements :meth:`law` for its equation.
    """

    name = ""

    def __init__(self, gains: GainsT, inertia: np.ndarray) -> None:
        self.gains = gains
        self.inertia = np.asarray(inertia, dtype=float)
        profile = getattr(gains, "performance", None)
        self.funnel: Funnel | None = None
        if profile is not None:
            # gains with a performance function carry its funnel's settings too (FPBSMC, PBC)
            g = cast(PerformanceGains, gains)
            self.funnel = Funnel(profile, g.sigma, g.breach_margin, g.breach_policy)

    def reset(self) -> None:
        if self.funnel is not None:
            self.funnel.reset()

    def compute(self, t: float, measurement: Measurement, reference: ReferenceSample) -> ControlOutput:
        error = measurement.attitude - reference.attitude
        error_rate = measurement.attitude_rate - reference.rate
        return self.law(t, measurement.attitude_rate, error, error_rate, reference)

    def law(
        self,
        t: float,
        rate: np.ndarray,
        error: np.ndarray,
        error_rate: np.ndarray,
        reference: ReferenceSample,
    ) -> ControlOutput:
        raise NotImplementedError


def gyroscopic_torque(inertia: np.ndarray, rate: np.ndarray) -> np.ndarray:
    """``x2 x (Ip x2)``, the feed-forward term common to (53)-(57)."""
    return cross(rate, inertia @ rate)


def finite_or_zero(torque: np.ndarray) -> np.ndarray:
    """Last line of defence: a non-finite torque component becomes zero (never reaches a plant)."""
    return np.where(np.isfinite(torque), torque, 0.0)


class LawInfo(Protocol):
    """What a control stack's caller reads from its law."""

    @property
    def inertia(self) -> np.ndarray: ...


class ControlStackLike(Protocol):
    """What a loop steps: :class:`ControlStack` or its compiled twin,
    :class:`~hil.core.controllers.compiled.CompiledStack` (the two are interchangeable)."""

    @property
    def law(self) -> LawInfo: ...
    @property
    def rejected_measurements(self) -> int: ...

    def reset(self) -> None: ...

    def step(
        self, t: float, measurement: Measurement, reference: ReferenceSample, dt: float
    ) -> ControlOutput: ...


class ControlStack:
    """A control law with an optional SMDO, the E1 compensation form and an optional torque limit."""

    def __init__(
        self,
        law: Controller,
        observer: SlidingModeDisturbanceObserver | None = None,
        compensation: Compensation = "corrected",
        torque_limit_Nm: float | None = None,
        output_mask: np.ndarray | None = None,
    ) -> None:
        self.law = law
        self.output_mask = None if output_mask is None else np.asarray(output_mask, float)
        self.observer = observer
        self.compensation = compensation
        self.torque_limit = torque_limit_Nm
        self.reset()

    def reset(self) -> None:
        self.law.reset()
        if self.observer is not None:
            self.observer.reset()
        self._previous_torque = np.zeros(3)
        self.rejected_measurements = 0

    def step(
        self, t: float, measurement: Measurement, reference: ReferenceSample, dt: float
    ) -> ControlOutput:
        """One control step: update the observer, evaluate the law, compensate, limit.

        A non-finite measurement is rejected: no state changes, the last torque is held, and
        ``rejected_measurements`` counts it.
        """
        if not (np.isfinite(measurement.attitude).all() and np.isfinite(measurement.attitude_rate).all()):
            self.rejected_measurements += 1
            held = self.observer.estimate if self.observer is not None else np.zeros(3)
            return ControlOutput(self._previous_torque.copy(), held, diagnostics={"rejected": np.ones(1)})
        estimate = np.zeros(3)
        if self.observer is not None:
            estimate = self.observer.update(measurement.attitude_rate, self._previous_torque, dt)
        output = self.law.compute(t, measurement, reference)
        if self.observer is not None:
            if self.compensation == "corrected":
                output.torque = output.torque - estimate
            else:
                output.torque = output.torque - self.observer.inverse_inertia @ estimate
        output.torque = finite_or_zero(output.torque)
        if self.output_mask is not None:
            output.torque = output.torque * self.output_mask
        if self.torque_limit is not None:
            output.torque = np.clip(output.torque, -self.torque_limit, self.torque_limit)
        output.disturbance_estimate = estimate
        self._previous_torque = output.torque
        return output
