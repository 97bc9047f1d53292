"""The plant server's per-step calls are the plant models' general ones, bit for bit.

The server steps a plant with one compiled call (``Plant.advance_checked``: the step under
``torque + tau_d`` and the envelope check) and writes the STATE payload with another
(``Plant.report``). Both are pinned here to the general path the in-process simulator uses
(``Plant.step``, ``Plant.measurement``, the state's parts, :func:`state_violation`), on both plant
models, under brake actuation (the 9-DOF's brake torque and deflections in play), and on states
driven out of the envelope and to NaN.
"""

from __future__ import annotations

import numpy as np
import pytest

from hil.config.scenario import PlantActuation, build_plant, load_scenario
from hil.core.plants.base import REPORT
from hil.core.plants.nine_dof import NineDofPlant
from hil.core.plants.nine_dof_kernel import ATTITUDE_B, ATTITUDE_P, POSITION, RATE_B, RATE_P, VELOCITY, part
from hil.core.plausibility import ENVELOPE, STATE_VIOLATIONS, state_violation
from hil.io.protocol import FIELDS, INDEX, MessageType
from plant_server.server import LIMITS, STATE_ROWS, brake_deflections, state_payload

H = 1e-3


def _general_payload(plant, tau_d: np.ndarray, applied: np.ndarray) -> np.ndarray:
    """The STATE values as the server built them before ``Plant.report``: from the measurement and
    the state's parts, by name."""
    m = plant.measurement()
    if isinstance(plant, NineDofPlant):
        x = plant.state
        parts = {
            "body_rate": part(x, RATE_P),
            "substage_attitude": part(x, ATTITUDE_B),
            "position": part(x, POSITION),
            "velocity": part(x, VELOCITY),
        }
    else:
        parts = {"body_rate": plant.state[3:6], "substage_attitude": 0.0, "position": 0.0, "velocity": 0.0}
    fields = {"attitude": m.attitude, "attitude_rate": m.attitude_rate, **parts}
    fields |= {"disturbance": tau_d, "applied_torque": applied}
    values = np.empty((STATE_ROWS, 3))
    for name, row in INDEX[MessageType.STATE].items():
        values[row] = fields[name]
    return values


def _general_violation(plant) -> str | None:
    x = plant.state
    if isinstance(plant, NineDofPlant):
        return state_violation(
            x[ATTITUDE_P : ATTITUDE_B + 3], x[RATE_P : RATE_B + 3], x[VELOCITY : VELOCITY + 3], ENVELOPE
        )
    return state_violation(x[:3], x[3:6], None, ENVELOPE)


def test_the_plants_report_is_the_head_of_the_state_layout():
    assert FIELDS[MessageType.STATE][: len(REPORT)] == REPORT
    assert LIMITS.tolist() == [ENVELOPE.attitude_rad, ENVELOPE.rate_rad_s, ENVELOPE.speed_m_s]


@pytest.mark.parametrize("model", ["nine_dof", "second_order"])
def test_the_checked_step_and_the_report_equal_the_general_path_bit_for_bit(model):
    """Two copies of the plant, each behind its own brake actuation: one stepped as the simulator
    does, one as the server does; equal states, payloads, deflections and verdicts every step."""
    scenario = load_scenario("demo_brakes").with_duration(0.3)
    general, fast = build_plant(scenario, model), build_plant(scenario, model)
    stages = PlantActuation(scenario, general, H), PlantActuation(scenario, fast, H)
    rng = np.random.default_rng(7)
    truth = np.zeros((4, STATE_ROWS, 3))  # the server's ring: payloads written in place
    brakes = np.zeros((2, 3))
    applied = np.zeros(3)
    moved = 0.0
    for k in range(300):
        tau_d = rng.normal(0.0, 2e3, 3)
        values = state_payload(fast, tau_d, applied, truth[k % 4])
        assert values.base is truth and np.array_equal(values, _general_payload(general, tau_d, applied)), k
        command = rng.normal(0.0, 5e4, 3)
        torque_general = stages[0].torque(command)
        torque = stages[1].torque(command)
        assert np.array_equal(torque_general, torque)
        brake_deflections(general, stages[0], brakes[0])
        brake_deflections(fast, stages[1], brakes[1])
        assert np.array_equal(brakes[0], brakes[1]) and brakes[1, 2] == brakes[1, 1] - brakes[1, 0]
        moved = max(moved, abs(brakes[1, 2]))
        general.step(torque_general + tau_d, H)
        code = fast.advance_checked(torque, truth[k % 4, INDEX[MessageType.STATE]["disturbance"]], H, LIMITS)
        assert np.array_equal(general.state, fast.state), k
        assert code == 0 and _general_violation(general) is None
        applied = torque
    assert moved > 1e-3  # the brakes really moved (the 9-DOF's brake torque and deflections in play)
    if model == "nine_dof":
        assert fast.time == general.time


@pytest.mark.parametrize("model", ["nine_dof", "second_order"])
@pytest.mark.parametrize(
    ("torque", "expected"),
    [(1e12, "state_out_of_envelope"), (np.inf, "state_nonfinite"), (np.nan, "state_nonfinite")],
)
def test_the_checked_step_finds_what_the_general_check_finds(model, torque, expected):
    """A torque that throws the plant out of the envelope (or to NaN): the compiled verdict is
    nonzero on the step the general check first names, and the states stay equal throughout."""
    scenario = load_scenario("demo_realtime")
    general, fast = build_plant(scenario, model), build_plant(scenario, model)
    push, tau_d = np.array([0.0, 0.0, torque]), np.zeros(3)
    for k in range(50):
        general.step(push + tau_d, H)
        code = fast.advance_checked(push, tau_d, H, LIMITS)
        assert np.array_equal(general.state, fast.state, equal_nan=True), k
        violation = _general_violation(general)
        assert STATE_VIOLATIONS[code] == violation, k
        if violation is not None:
            assert violation == expected
            break
    else:
        pytest.fail("the push never left the envelope")
