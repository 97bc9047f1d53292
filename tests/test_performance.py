"""Performance functions (26)/(57), the error transformation (28)-(34) and the funnel (SPEC 4, 9)."""

import numpy as np
import pytest

from hil.core.performance import (
    ExponentialPerformance,
    FiniteTimePerformance,
    Funnel,
    bound_limits,
    transform_error,
)

FT = FiniteTimePerformance(initial=0.1, final=0.0012, settling_time=1.5, shape=0.45)
EXP = ExponentialPerformance(initial=0.1, final=0.005, rate_constant=1.0)


def test_finite_time_function_values():
    assert FT(0.0).value == pytest.approx(0.1)
    assert FT(1.5).value == pytest.approx(0.0012)
    assert FT(7.0).value == pytest.approx(0.0012)
    # Midway: ((Tf - t)/Tf)^(1/(1-v)) (F0 - F_Tf) + F_Tf, evaluated by hand.
    assert FT(0.75).value == pytest.approx(0.5 ** (1 / 0.55) * (0.1 - 0.0012) + 0.0012, rel=1e-12)
    assert FT(7.0).rate == 0.0 and FT(7.0).acceleration == 0.0


@pytest.mark.parametrize("profile", [FT, EXP], ids=["finite_time", "exponential"])
@pytest.mark.parametrize("t", [0.05, 0.4, 0.9, 1.3, 1.45])
def test_performance_derivatives_match_finite_differences(profile, t):
    d = 1e-6
    rate_fd = (profile(t + d).value - profile(t - d).value) / (2 * d)
    accel_fd = (profile(t + d).rate - profile(t - d).rate) / (2 * d)
    assert profile(t).rate == pytest.approx(rate_fd, rel=1e-6)
    assert profile(t).acceleration == pytest.approx(accel_fd, rel=1e-5)


def test_second_derivative_is_finite_near_tf():
    # v < 1/2: d2F/dt2 ~ r^(k-2) is unbounded as t -> Tf; sampled values stay finite.
    for t in (1.5 - 1e-3, 1.5 - 1e-9, 1.5 - 1e-15, np.nextafter(1.5, 0)):
        assert np.isfinite(FT(t).acceleration)


def paper_transform(e_norm, sigma, upper):
    """Paper (28), written out separately for each branch (independent of the implementation)."""
    if upper:
        return np.log((sigma + e_norm) / (sigma * (1 - e_norm)))
    return np.log(sigma * (1 + e_norm) / (sigma - e_norm))


@pytest.mark.parametrize("sigma", [1.0, 0.6])
@pytest.mark.parametrize("upper", [True, False])
def test_transform_matches_paper_and_inverts(sigma, upper):
    lo, hi = bound_limits(np.array(upper), sigma)
    bound = FT(0.3)
    for e_norm in np.linspace(-float(lo) * 0.99, float(hi) * 0.99, 21):
        tr = transform_error(np.array(e_norm * bound.value), np.array(0.0), bound, np.array(upper), sigma)
        assert tr.epsilon == pytest.approx(paper_transform(e_norm, sigma, upper), abs=1e-12)
        x = np.exp(tr.epsilon)
        recovered = lo * hi * (x - 1) / (hi + lo * x)  # inverse of (28)
        assert recovered == pytest.approx(e_norm, abs=1e-12)
        assert not tr.breached


@pytest.mark.parametrize("profile", [FT, EXP], ids=["finite_time", "exponential"])
def test_kappa_gamma_and_their_rates_match_finite_differences(profile):
    """Along e(t) = 0.3 F(t) sin(5t): d eps/dt, d kappa/dt, d gamma/dt against central differences."""

    def error(t):
        return 0.3 * profile(t).value * np.sin(5 * t) + 0.01 * profile(t).value

    def terms(t):
        d = 1e-7
        e = np.array([error(t)])
        de = np.array([(error(t + d) - error(t - d)) / (2 * d)])
        return transform_error(e, de, profile(t), np.array([True]))

    d = 1e-5
    for t in (0.2, 0.7, 1.2):
        now, ahead, behind = terms(t), terms(t + d), terms(t - d)
        assert now.epsilon_rate == pytest.approx((ahead.epsilon - behind.epsilon) / (2 * d), rel=1e-5)
        assert now.kappa_rate == pytest.approx((ahead.kappa - behind.kappa) / (2 * d), rel=1e-4)
        assert now.gamma_rate == pytest.approx((ahead.gamma - behind.gamma) / (2 * d), rel=1e-5)
        # kappa = (dT/de')/F and gamma = (dF/dt)/F, (34):
        e_norm = error(t) / profile(t).value
        assert now.kappa == pytest.approx((1 / (1 + e_norm) + 1 / (1 - e_norm)) / profile(t).value)
        assert now.gamma == pytest.approx(profile(t).rate / profile(t).value)


def test_transform_beyond_the_bound_is_finite_and_flagged():
    bound = FT(2.0)
    errors = np.array([1.5, -3.0, 0.999999]) * bound.value
    tr = transform_error(errors, np.array([1.0, -1.0, 0.0]), bound, np.array([True, True, True]))
    for field in ("epsilon", "epsilon_rate", "kappa", "kappa_rate", "gamma_rate"):
        assert np.isfinite(getattr(tr, field)).all(), field
    assert tr.breached.tolist() == [True, True, True]


def test_funnel_reset_puts_the_error_back_inside():
    funnel = Funnel(FT, sigma=1.0, breach_margin=1e-3, policy="reset", reset_fraction=0.5)
    funnel.evaluate(0.0, np.array([0.01, 0.0, 0.0]), np.zeros(3))
    e = np.array([0.01, 0.0, 0.0])  # at t = 2 s the funnel is 0.0012 wide: e' = 8.3
    terms, width = funnel.evaluate(2.0, e, np.zeros(3))
    assert terms.breached[0] and not terms.breached[1:].any()
    assert width[0] == pytest.approx(0.02)  # |e| / 0.5
    assert terms.epsilon[0] == pytest.approx(np.log(1.5 / 0.5))  # e' = 0.5 after the reset
    assert funnel.breach_count == 1
    # The widened funnel decays again over Tf from the reset time.
    _, later = funnel.evaluate(2.0 + 1.5, np.zeros(3), np.zeros(3))
    assert later[0] == pytest.approx(0.0012)
