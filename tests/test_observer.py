"""SMDO (9)-(20): convergence to a constant and a sinusoidal lumped disturbance (SPEC 3)."""

import numpy as np
import pytest

from hil.core.observer import ObserverGains, SlidingModeDisturbanceObserver
from hil.core.plants.second_order import SecondOrderPlant

H = 1e-3


def run_observer(inertia, disturbance, seconds=3.0, gains=None):
    """Second-order plant under a PD torque plus ``disturbance(t)``; the SMDO watches."""
    plant = SecondOrderPlant(inertia)
    observer = SlidingModeDisturbanceObserver(gains or ObserverGains(), inertia)
    torque = np.zeros(3)
    t_all, estimate, truth = [], [], []
    for k in range(int(seconds / H)):
        t = k * H
        m = plant.measurement()
        d_hat = observer.update(m.attitude_rate, torque, H)
        torque = inertia @ (-4.0 * m.attitude - 4.0 * m.attitude_rate + np.array([0, 0, 0.1 * np.sin(t)]))
        d = disturbance(t)
        t_all.append(t)
        estimate.append(d_hat)
        truth.append(d)
        plant.step(torque + d, H)
    return np.array(t_all), np.array(estimate), np.array(truth)


def convergence_time(t, estimate, truth, tolerance):
    """Last time the yaw estimate error exceeds ``tolerance`` (N m)."""
    bad = np.nonzero(np.abs(estimate[:, 2] - truth[:, 2]) > tolerance)[0]
    return 0.0 if bad.size == 0 else t[bad[-1]]


def chatter(inertia):
    """Expected chatter amplitude of D_hat per axis: about n h |Ip| (see hil.core.observer)."""
    return ObserverGains().n * H * np.abs(inertia).sum(axis=1)


def test_smdo_converges_to_a_constant_disturbance(heavy_inertia):
    d0 = np.array([0.0, 0.0, 20000.0])
    t, est, truth = run_observer(heavy_inertia, lambda t: d0)
    band = 1.2 * chatter(heavy_inertia)[2]  # 3.8e3 N m
    # Reaching: |d s1/dt| <= n = 80 rad/s^3, so Ip_zz^-1 D = 0.51 rad/s^2 takes >= 6 ms; bound 50 ms.
    assert convergence_time(t, est, truth, band) < 0.05
    after = t >= 0.5
    residual = est[after, 2] - truth[after, 2]
    assert abs(residual.mean()) < 0.01 * 20000  # no bias: measured 0.7 %
    assert np.sqrt(np.mean(residual**2)) < 0.7 * chatter(heavy_inertia)[2]  # measured 1.6e3 N m
    assert np.abs(residual).max() < band
    assert np.abs(est[after, :2]).max() < band  # diagonal Ip: nothing leaks to roll and pitch beyond chatter


def test_smdo_tracks_a_sinusoidal_disturbance(full_inertia):
    def d(t):
        return np.array([0.0, 0.0, 30000.0 * np.sin(2.0 * t)])

    t, est, truth = run_observer(full_inertia, d)
    band = 1.3 * chatter(full_inertia)
    assert convergence_time(t, est, truth, band[2]) < 0.05
    after = t >= 0.5
    residual = est[after] - truth[after]
    assert np.sqrt(np.mean(residual[:, 2] ** 2)) < 0.1 * 30000 / np.sqrt(2)  # measured 1.8e3 N m
    assert (np.abs(residual).max(axis=0) < band).all()  # every axis inside its chatter band


def test_observer_surface_equals_s1_minus_scaled_disturbance(heavy_inertia):
    """SPEC 3 check: with (19), s = s1 - Ip^-1 D (one step late in the discrete form)."""
    observer = SlidingModeDisturbanceObserver(ObserverGains(), heavy_inertia)
    plant = SecondOrderPlant(heavy_inertia)
    d = np.array([0.0, 0.0, 15000.0])
    torque = np.array([0.0, 0.0, 1000.0])
    s1_before = []
    for _ in range(400):
        s1_before.append(observer.s1.copy())
        observer.update(plant.measurement().attitude_rate, torque, H)
        plant.step(torque + d, H)
    expected = s1_before[-1][2] - (np.linalg.inv(heavy_inertia) @ d)[2]
    assert observer.surface[2] == pytest.approx(expected, abs=2e-3)


def _closed_loop_peak_estimate(implementation: str, gap: int, substep: bool) -> tuple[float, np.ndarray]:
    """FPBSMC + SMDO on the demo's plant (second order), the controller silent for ``gap`` steps at
    t = 1 s (the plant goes on with the held torque), then stepped once with ``dt = gap h``: the
    largest |D_hat| from then on, and the final D_hat."""
    from dataclasses import replace

    from hil.config.scenario import build_control, build_plant, build_reference, load_scenario

    s = load_scenario("demo_realtime")
    s = replace(s, scenario=replace(s.scenario, implementation=implementation))
    h = s.scenario.step_s
    control, ref, plant = build_control(s, "fpbsmc", True), build_reference(s), build_plant(s, "second_order")
    if not substep:  # as before substepping: every dt in one Euler step
        if implementation == "compiled":
            control.params["observer_max_step"] = 0.0
        else:
            control.observer.max_step_s = None
    t, torque, last, peak, estimate = 0.0, np.zeros(3), None, 0.0, np.zeros(3)
    for k in range(2000):
        sample = ref.sample(t)
        if k < 1000 or k >= 1000 + gap - 1:
            dt = h if last is None else (k - last) * h
            out = control.step(t, plant.measurement(), sample, dt)
            last, torque, estimate = k, out.torque, out.disturbance_estimate
            if k >= 1000:
                peak = max(peak, float(np.abs(estimate).max()))
        plant.step(torque, h)
        t += h
    return peak, estimate


@pytest.mark.parametrize("implementation", ["compiled", "python"])
def test_the_smdo_integrates_a_long_gap_in_steps_of_h(implementation):
    """A 100-step gap: forward Euler over 100 h made D_hat jump to ~150x its chattering level
    (3.1e5 N m against 2.2e3 without a gap); in steps of h it stays within 5x of it."""
    no_gap, _ = _closed_loop_peak_estimate(implementation, 1, True)
    substepped, _ = _closed_loop_peak_estimate(implementation, 100, True)
    one_step, _ = _closed_loop_peak_estimate(implementation, 100, False)
    assert substepped < 5 * no_gap
    assert one_step > 50 * no_gap  # the failure this mends, reproduced without substeps


def test_substeps_leave_a_single_step_bit_for_bit_and_the_twins_agree():
    from hil.core.observer import substeps

    assert substeps(H, H) == 1 and substeps(2 * H, H) == 2 and substeps(3 * H, H) == 3
    assert substeps(100 * H, H) == 100 and substeps(0.5 * H, H) == 1 and substeps(5 * H, None) == 1
    # dt = h: the same numbers with or without a max step (no gap ever substeps)
    a, b = (SlidingModeDisturbanceObserver(ObserverGains(), np.diag([1e4, 2e4, 3e4]), m) for m in (None, H))
    rng = np.random.default_rng(3)
    for _ in range(300):
        rate, torque = rng.normal(0, 0.1, 3), rng.normal(0, 1e3, 3)
        assert np.array_equal(a.update(rate, torque, H), b.update(rate, torque, H))
    # across a gap the compiled stack and the Python stack stay twins
    _, compiled = _closed_loop_peak_estimate("compiled", 37, True)
    _, python = _closed_loop_peak_estimate("python", 37, True)
    np.testing.assert_allclose(compiled, python, rtol=1e-9, atol=1e-6)
