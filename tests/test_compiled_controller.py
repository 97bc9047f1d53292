"""The compiled control step (every law, with and without the SMDO) equals the Python reference stack."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hil.config.scenario import build_control, load_scenario
from hil.core.controllers.compiled import CompiledStack
from hil.core.plants.base import Measurement
from hil.core.references import ReferenceSample
from hil.sim.simulator import simulate


def _reference(scenario):
    return replace(scenario, scenario=replace(scenario.scenario, implementation="reference"))


@pytest.mark.parametrize(
    ("name", "observer"),
    [("iv_b1_no_faults", False), ("iv_b2_fault_a", True), ("iv_b2_fault_c", True), ("iv_b2_fault_d", False),
     ("iv_b2_fault_d", True), ("iv_b3_chirp", True), ("demo_realtime", True)],
)  # fmt: skip
def test_compiled_equals_reference_over_a_run(name, observer):
    scenario = load_scenario(name).with_duration(3.0)
    fast = simulate(scenario, "fpbsmc", observer)
    slow = simulate(_reference(scenario), "fpbsmc", observer)
    if scenario.servo is None:
        _assert_same_run(fast, slow)
    else:
        # The BLDC servos' 12-bit potentiometer turns a 1e-15 torque difference into a whole count
        # now and then, and the closed loop carries it on (measured: 5e-9 rad after 3 s).
        scale = np.abs(slow.commanded_torque).max()
        assert np.abs(fast.commanded_torque - slow.commanded_torque).max() <= 1e-5 * scale
        assert np.abs(fast.attitude - slow.attitude).max() <= 1e-7


@pytest.mark.parametrize("controller", ["smc", "bsmc", "pbc"])
@pytest.mark.parametrize(("name", "observer"), [("iv_a2_fault_model", False), ("iv_b2_fault_c", True),
                                                ("iv_b2_fault_d", False), ("iv_b3_chirp", True)])  # fmt: skip
def test_compiled_baselines_equal_reference(controller, name, observer):
    scenario = load_scenario(name).with_duration(3.0)
    fast = simulate(scenario, controller, observer)
    slow = simulate(_reference(scenario), controller, observer)
    assert np.isnan(slow.law_bound).all() == (controller != "pbc")
    _assert_same_run(fast, slow)


def _assert_same_run(fast, slow):
    scale = np.abs(slow.commanded_torque).max()
    assert np.abs(fast.commanded_torque - slow.commanded_torque).max() <= 1e-12 * scale
    assert np.abs(fast.attitude - slow.attitude).max() <= 1e-12
    assert np.abs(fast.disturbance_estimate - slow.disturbance_estimate).max() <= 1e-9 * scale
    assert np.array_equal(fast.breached, slow.breached)
    assert np.allclose(fast.law_bound, slow.law_bound, rtol=1e-14, atol=0, equal_nan=True)


def test_breach_resets_and_clamp_agree_with_reference():
    """Errors that leave the funnel: both implementations reset (or clamp) the same way."""
    scenario = load_scenario("iv_b2_fault_d")
    for policy in ("reset", "clamp"):
        gains = replace(scenario.gains, fpbsmc=replace(scenario.gains.fpbsmc, breach_policy=policy))
        sc = replace(scenario, gains=gains)
        fast = build_control(sc, "fpbsmc", True)
        slow = build_control(_reference(sc), "fpbsmc", True)
        assert isinstance(fast, CompiledStack)
        rng = np.random.default_rng(5)
        for k in range(400):
            t = k * 0.001
            m = Measurement(rng.normal(0, 0.2, 3), rng.normal(0, 1.0, 3))
            ref = ReferenceSample(np.zeros(3), np.zeros(3), np.zeros(3))
            a, b = fast.step(t, m, ref, 0.001), slow.step(t, m, ref, 0.001)
            assert np.allclose(a.torque, b.torque, rtol=1e-11, atol=1e-6), (policy, k)
            assert np.array_equal(a.breached, b.breached)
        assert fast.breach_count == slow.law.funnel.breach_count > 0


def test_non_finite_measurement_is_rejected_and_changes_nothing():
    stack = build_control(load_scenario("iv_b2_fault_c"), "fpbsmc", True)
    ref = ReferenceSample(np.zeros(3), np.zeros(3), np.zeros(3))
    first = stack.step(0.0, Measurement(np.full(3, 0.01), np.zeros(3)), ref, 0.001)
    state = stack.state.copy()
    held = stack.step(0.001, Measurement(np.array([np.nan, 0, 0]), np.zeros(3)), ref, 0.001)
    assert stack.rejected_measurements == 1
    assert np.array_equal(held.torque, first.torque)
    assert np.array_equal(stack.state, state)
