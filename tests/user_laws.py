"""Users' laws for tests/test_user_controller.py, loaded by file path (``tests/user_laws.py:NAME``).

Each is a :class:`hil.core.controllers.base.UserController`: a law that raises, one that returns a
non-finite torque, one too slow for 1 kHz, and the paper's FPBSMC (its Python reference law) through
the plug-in path, to set beside the built-in one.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from hil.core.controllers import FpbsmcGains, PrescribedPerformanceBacksteppingSlidingMode
from hil.core.controllers.base import ControllerSetup, ControlOutput

FAIL_AFTER_S = 0.05  # the failing laws work until then, so that the loop is running when they fail


class RaisingLaw:
    def __init__(self, setup: ControllerSetup) -> None:
        self.inertia = setup.inertia

    def reset(self) -> None:
        pass

    def step(self, t, measurement, reference, dt):
        if t >= FAIL_AFTER_S:
            raise ZeroDivisionError("the user's law divided by zero")
        return np.zeros(3)


class NanLaw(RaisingLaw):
    def step(self, t, measurement, reference, dt):
        return np.array([0.0, 0.0, np.nan if t >= FAIL_AFTER_S else 0.0])


@dataclass(frozen=True)
class SlowParameters:
    cpu_ms: float = 3.0  # CPU time burnt per step


class SlowLaw(RaisingLaw):
    """Burns ``cpu_ms`` of this thread's CPU time per step: too slow for 1 kHz on any host."""

    Parameters = SlowParameters

    def __init__(self, setup: ControllerSetup, parameters: SlowParameters) -> None:
        super().__init__(setup)
        self.cpu_ns = int(parameters.cpu_ms * 1e6)

    def step(self, t, measurement, reference, dt):
        end = time.thread_time_ns() + self.cpu_ns
        while time.thread_time_ns() < end:
            pass
        return np.zeros(3)


class SleepingLaw(RaisingLaw):
    """Sleeps 3 ms per step: little CPU time, but 3 ms of wall time the law itself gives up."""

    def step(self, t, measurement, reference, dt):
        time.sleep(0.003)
        return np.zeros(3)


class PaperFpbsmc:
    """The paper's FPBSMC (53), its Python reference law, as a user's law (default gains: Table I)."""

    Parameters = FpbsmcGains

    def __init__(self, setup: ControllerSetup, parameters: FpbsmcGains) -> None:
        self.law = PrescribedPerformanceBacksteppingSlidingMode(parameters, setup.inertia)

    def reset(self) -> None:
        self.law.reset()

    def step(self, t, measurement, reference, dt) -> ControlOutput:
        return self.law.compute(t, measurement, reference)


class HugeTorque(RaisingLaw):
    """A finite torque the plant cannot survive: it diverges on the first step."""

    def step(self, t, measurement, reference, dt):
        return np.full(3, 1e300)


class RaisesInInit:
    def __init__(self, setup: ControllerSetup) -> None:
        raise RuntimeError("no calibration file")

    def reset(self) -> None:
        pass

    def step(self, t, measurement, reference, dt):
        return np.zeros(3)


class RaisesInReset(RaisingLaw):
    def reset(self) -> None:
        raise KeyError("state")


class StringTorque(RaisingLaw):
    def step(self, t, measurement, reference, dt):
        return ["1.0", "0.0", "0.0"]


class BoolTorque(RaisingLaw):
    def step(self, t, measurement, reference, dt):
        return [True, False, 0.0]


class ComplexTorque(RaisingLaw):
    def step(self, t, measurement, reference, dt):
        return np.array([1.0 + 2.0j, 0.0, 0.0])


class ExitingLaw(RaisingLaw):
    """Calls ``sys.exit`` (a SystemExit, no Exception): the law's failure, not the client's end."""

    def step(self, t, measurement, reference, dt):
        if t >= FAIL_AFTER_S:
            raise SystemExit("the user's law called exit()")
        return np.zeros(3)


class InterruptingLaw(RaisingLaw):
    """Raises KeyboardInterrupt itself (no SIGINT came): the law's failure."""

    def step(self, t, measurement, reference, dt):
        if t >= FAIL_AFTER_S:
            raise KeyboardInterrupt
        return np.zeros(3)


class WrongBoundLaw(RaisingLaw):
    """Returns a bound of two values per step (the COMMAND payload has three)."""

    def step(self, t, measurement, reference, dt):
        bound = np.ones(2) if t >= FAIL_AFTER_S else np.ones(3)
        return ControlOutput(np.zeros(3), bound=bound, breached=np.zeros(3, dtype=bool))


class ExitingAtBuild(RaisingLaw):
    """Calls ``sys.exit`` in its constructor: a law that cannot be built (exit 2), not a silent end."""

    def __init__(self, setup):
        raise SystemExit(0)


class InterruptingAtReset(RaisingLaw):
    """Raises KeyboardInterrupt itself in reset: a law that cannot be reset (exit 2)."""

    def reset(self):
        raise KeyboardInterrupt
