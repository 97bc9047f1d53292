"""Faults (55), (58)-(61), references (SPEC 7), white noise."""

import numpy as np
import pytest

from hil.config.scenario import build_fault_schedule, load_scenario
from hil.core.disturbances import WhiteNoiseTorque
from hil.core.faults import FaultyActuator
from hil.core.references import ChirpReference, SinusoidReference, TrackingDifferentiatorStep

YAW = np.array([0.0, 0.0, 1.0])


@pytest.mark.parametrize(
    "name, t, eta, bias",
    [
        ("iv_a2_fault_model", 0.3, 1.0, 0.0),
        ("iv_a2_fault_model", 1.0, 1.0, 50000 * np.sin(3 * 1.0 - 0.02)),
        ("iv_a2_fault_model", 2.5, 0.5, 50000 * np.sin(3 * 2.5 - 0.02)),
        ("iv_b2_fault_a", 0.2, 1.0, 0.0),
        ("iv_b2_fault_a", 0.6, 1.0, 10000 * np.sin(0.3 * 0.6 - 2)),
        ("iv_b2_fault_a", 1.2, 0.8, 0.0),
        ("iv_b2_fault_b", 0.8, 1.0, 30000 * np.sin(0.3 * 0.8 - 2)),
        ("iv_b2_fault_b", 3.0, 0.7, 30000 * np.sin(0.3 * 3.0 - 2)),
        ("iv_b2_fault_c", 3.0, 0.4, 60000 * np.sin(0.3 * 3.0 - 2)),
        ("iv_b2_fault_d", 0.29, 1.0, 0.0),
        ("iv_b2_fault_d", 5.0, 0.1, 100000 * np.sin(0.3 * 5.0 - 2)),
    ],
)
def test_fault_schedules_reproduce_the_paper_exactly(name, t, eta, bias):
    schedule = build_fault_schedule(load_scenario(name))
    efficiency, magnetic_bias = schedule.at(t)
    assert efficiency.tolist() == [1.0, 1.0, eta]
    assert magnetic_bias[2] == pytest.approx(bias, rel=1e-15, abs=1e-12)
    assert magnetic_bias[:2].tolist() == [0.0, 0.0]
    actuator = FaultyActuator(schedule)
    tau = np.array([100.0, -200.0, 12345.0])
    assert actuator.deliver(t, tau) == pytest.approx(efficiency * tau + magnetic_bias, rel=1e-15)


def test_actuation_delay_shifts_the_command_by_whole_steps():
    schedule = build_fault_schedule(load_scenario("iv_b1_no_faults"))
    actuator = FaultyActuator(schedule, delay_steps=3)
    delivered = [actuator.deliver(0.0, np.full(3, float(k)))[0] for k in range(6)]
    assert delivered == [0.0, 0.0, 0.0, 0.0, 1.0, 2.0]


def test_tracking_differentiator_reaches_and_holds_the_step():
    h = 1e-3
    td = TrackingDifferentiatorStep(0.15, h, YAW, speed_factor=20.0, filter_steps=5.0)
    t = np.arange(0, 3.0, h)
    samples = [td.sample(tk) for tk in t]
    x = np.array([s.attitude[2] for s in samples])
    v = np.array([s.rate[2] for s in samples])
    # Time-optimal with acceleration limit r = 20: reaching 0.15 takes at least 2 sqrt(0.15/20) = 0.173 s.
    reached = t[np.argmax(np.abs(x - 0.15) < 0.0015)]
    assert 0.15 <= reached <= 0.30
    assert x.max() <= 0.15 * (1 + 1e-3)  # overshoot below 0.1 %
    assert np.abs(x[t >= 0.5] - 0.15).max() < 1e-4
    # v2 is the derivative of v1 (the TD's own integration).
    assert np.allclose(np.diff(x), h * v[:-1], atol=1e-12)


@pytest.mark.parametrize(
    "ref",
    [
        SinusoidReference(0.2, 1.0, -0.15, 0.0, YAW),
        ChirpReference(0.2, 0.1, 0.5, 3.0, 10.0, YAW),
    ],
    ids=["sinusoid", "chirp"],
)
def test_reference_derivatives_match_finite_differences(ref):
    d = 1e-6
    for t in (0.1, 2.0, 7.3, 12.0):
        ahead, behind, now = ref.sample(t + d), ref.sample(t - d), ref.sample(t)
        assert now.rate[2] == pytest.approx((ahead.attitude[2] - behind.attitude[2]) / (2 * d), abs=1e-8)
        assert now.acceleration[2] == pytest.approx((ahead.rate[2] - behind.rate[2]) / (2 * d), abs=1e-6)
    assert SinusoidReference(0.2, 1.0, -0.15, 0.0, YAW).sample(0.0).attitude[2] == pytest.approx(
        0.2 * np.sin(-0.15)
    )


def test_white_noise_is_seeded_held_and_has_its_standard_deviation():
    noise = WhiteNoiseTorque(2000.0, 0.001, seed=5, axes_mask=YAW)
    values = np.array([noise.sample(k * 0.0005)[2] for k in range(40000)])
    assert np.all(values[0::2] == values[1::2])  # held over its 1 ms sample time
    assert np.std(values) == pytest.approx(2000.0, rel=0.03)
    assert abs(np.mean(values)) < 3 * 2000 / np.sqrt(20000)
    again = WhiteNoiseTorque(2000.0, 0.001, seed=5, axes_mask=YAW)
    assert np.array_equal(values, [again.sample(k * 0.0005)[2] for k in range(40000)])
