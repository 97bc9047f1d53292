"""FPBSMC (53) and the baselines: their defining closed-loop identities, E1, breach, limits."""

from dataclasses import replace

import numpy as np
import pytest

from hil.core.controllers import (
    BacksteppingSlidingMode,
    BsmcGains,
    ControlStack,
    FpbsmcGains,
    PbcGains,
    PrescribedPerformanceBackstepping,
    PrescribedPerformanceBacksteppingSlidingMode,
)
from hil.core.observer import ObserverGains, SlidingModeDisturbanceObserver
from hil.core.plants.base import Measurement
from hil.core.references import SinusoidReference
from hil.core.switching import saturation
from hil.core.vectors import cross

REF = SinusoidReference(0.2, 1.0, -0.15, 0.0, np.array([1.0, 1.0, 1.0]))


def closed_loop_rate(inertia, torque, rate, disturbance):
    return np.linalg.solve(inertia, torque + disturbance - cross(rate, inertia @ rate))


@pytest.mark.parametrize("t", [0.3, 0.9, 1.4, 2.5])
def test_fpbsmc_gives_the_reaching_law_when_the_estimate_is_exact(full_inertia, t):
    """With D_hat = D: dS/dt = -lambda S - mu sat(S) (SPEC 5), by central differences along the flow."""
    gains = FpbsmcGains(c=1.0, P_Tf=0.0012)
    law = PrescribedPerformanceBacksteppingSlidingMode(gains, full_inertia)
    x1 = REF.sample(t).attitude + np.array([0.004, -0.003, 0.002]) * gains.performance(t).value / 0.01
    x2 = REF.sample(t).rate + np.array([0.01, 0.02, -0.015])
    disturbance = np.array([3000.0, -5000.0, 40000.0])
    law.compute(
        0.0, Measurement(np.array([0.02, 0.02, 0.02]), np.zeros(3)), REF.sample(0.0)
    )  # branch: e(0) > 0
    out = law.compute(t, Measurement(x1, x2), REF.sample(t))
    torque = out.torque - disturbance  # the stack's corrected compensation with D_hat = D
    acceleration = closed_loop_rate(full_inertia, torque, x2, disturbance)

    def surface(dt):
        m = Measurement(x1 + dt * x2 + 0.5 * dt**2 * acceleration, x2 + dt * acceleration)
        return law.compute(t + dt, m, REF.sample(t + dt)).diagnostics["surface"]

    d = 1e-6
    s_dot = (surface(d) - surface(-d)) / (2 * d)
    s = out.diagnostics["surface"]
    expected = -gains.lambda_ * s - gains.mu * saturation(s, gains.boundary_layer)
    assert s_dot == pytest.approx(expected, rel=1e-4, abs=1e-3)
    assert not out.breached.any()


def test_bsmc_gives_its_reaching_law(heavy_inertia):
    """(56): ds3/dt = -k2 s3 - k3 sign(s3) - e3 on the nominal plant."""
    gains = BsmcGains()
    law = BacksteppingSlidingMode(gains, heavy_inertia)
    t = 0.7
    x1 = REF.sample(t).attitude + np.array([0.01, -0.02, 0.005])
    x2 = REF.sample(t).rate + np.array([0.03, 0.01, -0.02])
    out = law.compute(t, Measurement(x1, x2), REF.sample(t))
    acceleration = closed_loop_rate(heavy_inertia, out.torque, x2, np.zeros(3))

    def s3(dt):
        m = Measurement(x1 + dt * x2 + 0.5 * dt**2 * acceleration, x2 + dt * acceleration)
        return law.compute(t + dt, m, REF.sample(t + dt)).diagnostics["surface"]

    d = 1e-6
    e3 = x1 - REF.sample(t).attitude
    s = out.diagnostics["surface"]
    assert (s3(d) - s3(-d)) / (2 * d) == pytest.approx(-gains.k2 * s - gains.k3 * np.sign(s) - e3, rel=1e-5)


def test_pbc_lyapunov_function_decreases_as_derived(heavy_inertia):
    """(57) with E2: V = eps'^2/2 + e4'^2/2 has dV/dt = -k4 eps'^2 - k5 e4'^2."""
    gains = PbcGains(k4=10.0, k5=10.0, rho_inf=0.005)
    law = PrescribedPerformanceBackstepping(gains, heavy_inertia)
    law.compute(0.0, Measurement(np.full(3, 0.01), np.zeros(3)), REF.sample(0.0))
    t = 0.8
    x1 = REF.sample(t).attitude + np.array([0.01, 0.005, 0.02])
    x2 = REF.sample(t).rate + np.array([0.01, -0.02, 0.005])
    out = law.compute(t, Measurement(x1, x2), REF.sample(t))
    acceleration = closed_loop_rate(heavy_inertia, out.torque, x2, np.zeros(3))

    def lyapunov(dt):
        m = Measurement(x1 + dt * x2 + 0.5 * dt**2 * acceleration, x2 + dt * acceleration)
        ref = REF.sample(t + dt)
        o = law.compute(t + dt, m, ref)
        eps = o.diagnostics["epsilon"]
        tr, _ = law.funnel.evaluate(t + dt, m.attitude - ref.attitude, m.attitude_rate - ref.rate)
        virtual = ref.rate + tr.gamma * (m.attitude - ref.attitude) - gains.k4 * eps / tr.kappa
        return 0.5 * eps**2 + 0.5 * (m.attitude_rate - virtual) ** 2, eps, m.attitude_rate - virtual

    d = 1e-6
    v_dot = (lyapunov(d)[0] - lyapunov(-d)[0]) / (2 * d)
    _, eps, rate_error = lyapunov(0.0)
    assert v_dot == pytest.approx(-gains.k4 * eps**2 - gains.k5 * rate_error**2, rel=1e-4)


def test_e1_printed_compensation_removes_almost_nothing(heavy_inertia):
    """E1: with Ip ~ 4e4, subtracting Ip^-1 D_hat leaves the disturbance; subtracting D_hat removes it."""
    from hil.core.plants.second_order import SecondOrderPlant

    disturbance = np.array([0.0, 0.0, 30000.0])
    results = {}
    for form in ("corrected", "printed", "none"):
        law = PrescribedPerformanceBacksteppingSlidingMode(FpbsmcGains(c=1.0, P_Tf=0.0012), heavy_inertia)
        observer = None if form == "none" else SlidingModeDisturbanceObserver(ObserverGains(), heavy_inertia)
        stack = ControlStack(law, observer, "corrected" if form == "none" else form)
        plant = SecondOrderPlant(heavy_inertia)
        compensation, errors = [], []
        for k in range(4000):
            t = k * 1e-3
            m, ref = plant.measurement(), REF.sample(t)
            out = stack.step(t, m, ref, 1e-3)
            compensation.append(law.compute(t, m, ref).torque[2] - out.torque[2])
            errors.append(m.attitude[2] - ref.attitude[2])
            plant.step(out.torque + disturbance, 1e-3)
        late = slice(2000, None)
        results[form] = (np.mean(compensation[late]), np.sqrt(np.mean(np.square(errors[late]))))
    corrected, printed, none = results["corrected"], results["printed"], results["none"]
    assert corrected[0] == pytest.approx(30000.0, rel=0.02)  # removes the disturbance
    assert abs(printed[0]) < 1e-3 * 30000.0  # removes almost none of it (a factor Ip^-1 ~ 2.5e-5)
    assert printed[1] == pytest.approx(none[1], rel=0.05)  # so it tracks like no observer at all
    assert corrected[1] < none[1] / 10


@pytest.mark.parametrize("policy", ["reset", "clamp"])
def test_funnel_breach_gives_finite_torque_and_a_recorded_breach(heavy_inertia, policy):
    """A disturbance far beyond the actuator's authority: the error leaves the bound; nothing is NaN."""
    from hil.core.plants.second_order import SecondOrderPlant

    gains = replace(FpbsmcGains(c=1.0, P_Tf=0.0012), breach_policy=policy)
    stack = ControlStack(
        PrescribedPerformanceBacksteppingSlidingMode(gains, heavy_inertia), torque_limit_Nm=2e5
    )
    plant = SecondOrderPlant(heavy_inertia)
    breaches, torques = 0, []
    for k in range(3000):
        t = k * 1e-3
        out = stack.step(t, plant.measurement(), REF.sample(t), 1e-3)
        breaches += int(out.breached.any())
        torques.append(out.torque)
        kick = np.array([0.0, 0.0, 5e6]) if 2.0 <= t < 2.05 else np.zeros(3)
        plant.step(out.torque + kick, 1e-3)
    torques = np.array(torques)
    assert np.isfinite(torques).all() and np.isfinite(plant.state).all()
    assert breaches > 0
    assert np.abs(torques).max() <= 2e5


def test_non_finite_measurement_is_rejected_without_touching_state(heavy_inertia):
    def make():
        law = PrescribedPerformanceBacksteppingSlidingMode(FpbsmcGains(), heavy_inertia)
        return ControlStack(law, SlidingModeDisturbanceObserver(ObserverGains(), heavy_inertia))

    clean, poisoned = make(), make()
    good = Measurement(np.array([0.01, 0.0, -0.02]), np.zeros(3))
    first = clean.step(0.0, good, REF.sample(0.0), 1e-3).torque
    assert np.array_equal(poisoned.step(0.0, good, REF.sample(0.0), 1e-3).torque, first)
    nan_reading = Measurement(np.array([np.nan, 0.0, np.inf]), np.zeros(3))
    bad = poisoned.step(0.001, nan_reading, REF.sample(0.001), 1e-3)
    assert np.array_equal(bad.torque, first) and poisoned.rejected_measurements == 1
    later = Measurement(np.array([0.011, 0.0, -0.019]), np.array([0.001, 0.0, 0.001]))
    assert np.array_equal(
        clean.step(0.001, later, REF.sample(0.001), 1e-3).torque,
        poisoned.step(0.001, later, REF.sample(0.001), 1e-3).torque,
    )
