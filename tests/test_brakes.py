"""Brake actuation (hil.core.actuation): the 9-DOF flown by its brakes against its own derivatives,
the allocation against scipy's bounded least squares, the chain's limits, and the applied torque
that the plant receives, the law and the SMDO see."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from hil.config.loading import ConfigError
from hil.config.parameters import PARAMS_DIR, load_parameter_set, trim_state
from hil.config.scenario import build_run, load_scenario
from hil.core.actuation import (
    REGULARISATION,
    actuation_parameters,
    actuation_step,
    allocate_brakes,
    brake_effectiveness,
    canopy_moment,
    initial_actuation_state,
)
from hil.core.plants import nine_dof_kernel as kernel
from hil.core.plants.nine_dof import NineDofModel, NineDofPlant, glide_quantities
from hil.sim.simulator import simulate_blocks


def _flown_by_brakes(
    name: str, brakes: list[float], seconds: float = 200.0
) -> tuple[NineDofModel, np.ndarray]:
    """The trimmed glide of ``name`` (brakes off), then the brakes set through the plant's brake
    input (not the model's options) and flown until steady."""
    model = NineDofModel(load_parameter_set(name))
    plant = NineDofPlant(model, trim_state(name))
    plant.actuate(np.array(brakes), np.zeros(3))
    for _ in range(int(seconds / 0.01)):
        plant.step(np.zeros(3), 0.01)
    return model, plant.state


@pytest.mark.parametrize("name", ["heavy", "scaled"])
def test_symmetric_brake_trim_matches_the_polar_with_its_brake_derivatives(name):
    """Both brakes at 0.3 through the brake input: the steady glide is the analytic glide of
    ``CL0 + CLa alpha + CLds ds`` and ``CD0 + CDa2 alpha^2 + CDds ds`` within 2 %, and it differs
    from the brakes-off glide (so the brakes did act)."""
    model, x = _flown_by_brakes(name, [0.3, 0.3])
    model.brakes[:] = 0.3  # glide_quantities reads the deflection of the model
    q = glide_quantities(model, x)
    assert q["glide_ratio"] == pytest.approx(q["analytic_glide_ratio"], rel=0.02)
    assert q["airspeed_m_s"] == pytest.approx(q["analytic_airspeed_m_s"], rel=0.02)
    assert q["sink_rate_m_s"] == pytest.approx(q["analytic_sink_rate_m_s"], rel=0.02)
    off = glide_quantities(NineDofModel(load_parameter_set(name)), trim_state(name))
    assert abs(q["airspeed_m_s"] - off["airspeed_m_s"]) > 0.02 * off["airspeed_m_s"]


@pytest.mark.parametrize(("name", "tolerance"), [("heavy", 0.02), ("scaled", 0.04)])
def test_asymmetric_brake_turn_rate_matches_the_control_derivative(name, tolerance):
    """Right brake 0.25 through the brake input: the canopy's steady yaw rate (canopy axes) is the one
    where its yaw moment vanishes, ``r = -(Cnda da + Cnb beta) 2V / (Cnr b) - Cnp p / Cnr``. Heavy set
    within 2 % (measured 1.6 %); the scaled set's joint and substage carry more of the moment
    (measured 3.3 %, held to 4 %)."""
    model, x = _flown_by_brakes(name, [0.0, 0.25])
    params = model.params
    aero, span = params.canopy.aerodynamics, params.canopy.span_m
    rig = math.radians(params.canopy.rigging_angle_deg)
    c, s = math.cos(rig), math.sin(rig)
    wp = kernel.part(x, kernel.RATE_P)
    tp = kernel.direction_cosines(*kernel.part(x, kernel.ATTITUDE_P))
    va = tp @ kernel.part(x, kernel.VELOCITY) + np.cross(wp, model.r_p)
    speed = float(np.linalg.norm(va))
    beta = math.asin(va[1] / speed)
    roll_rate, yaw_rate = c * wp[0] - s * wp[2], s * wp[0] + c * wp[2]
    predicted = (
        -(aero.Cnda * 0.25 + aero.Cnb * beta) * 2 * speed / (aero.Cnr * span)
        - aero.Cnp * roll_rate / aero.Cnr
    )
    assert yaw_rate > 0  # right brake turns right
    assert yaw_rate == pytest.approx(predicted, rel=tolerance)


def test_effectiveness_is_the_moment_the_model_makes():
    """``B`` by differences is exact: ``B (d - d0)`` equals the model's own moment change for a large
    deflection (the moment is affine in each brake), in the trim and in a turning, rolling state."""
    model = NineDofModel(load_parameter_set("heavy"))
    rng = np.random.default_rng(3)
    for x in (trim_state("heavy"), _flown_by_brakes("heavy", [0.0, 0.5], 30.0)[1]):
        b = np.zeros((3, 2))
        brake_effectiveness(0.0, x, np.zeros(2), model.record[()], model.panels, b)
        for _ in range(5):
            d = rng.uniform(0, 1, 2)
            change = np.subtract(
                canopy_moment(0.0, x, d, model.record[()], model.panels),
                canopy_moment(0.0, x, np.zeros(2), model.record[()], model.panels),
            )
            np.testing.assert_allclose(b @ d, change, rtol=1e-9, atol=1e-6)
    assert abs(b[2, 1]) > 5e3  # the heavy canopy's yaw per unit brake (issue figure: ~1e4 N m)


def test_allocation_is_the_bounded_least_squares_solution():
    """The closed-form allocation equals ``scipy.optimize.lsq_linear`` on the same weighted,
    regularised problem over random effectiveness, torques, weights and boxes."""
    rng = np.random.default_rng(11)
    out = np.zeros(2)
    for _ in range(300):
        b = rng.normal(0, 1e4, (3, 2))
        tau = rng.normal(0, 2e4, 3)
        w = rng.choice([0.0, 1.0], 3)
        w[rng.integers(3)] = 1.0
        lo = rng.uniform(-0.5, 0.2, 2)
        hi = lo + rng.uniform(0.0, 0.6, 2)
        allocate_brakes(b, tau, w, lo, hi, out)
        ridge = REGULARISATION * float(np.sum(w[:, None] * b**2))
        a = np.vstack([np.sqrt(w)[:, None] * b, math.sqrt(ridge) * np.eye(2)])
        rhs = np.concatenate([np.sqrt(w) * tau, np.zeros(2)])
        ref = lsq_linear(a, rhs, bounds=(lo, hi + 1e-15), tol=1e-12).x
        assert np.all(out >= lo - 1e-12) and np.all(out <= hi + 1e-12)
        cost, best = (float(np.sum((a @ u - rhs) ** 2)) for u in (out, ref))
        assert cost <= best * (1 + 1e-9) + 1e-9


def test_allocation_never_commands_beyond_travel_or_rate_and_reports_what_it_applied():
    """Driven by absurd and alternating torques, the brakes never leave ``[0, travel]`` nor move
    faster than the chain's rate; the applied torque is ``B (d - d0)`` of the deflections reached."""
    chain = load_parameter_set("heavy").brakes
    b = np.array([[3.9e3, -3.9e3], [0.0, 0.0], [-9.2e3, 9.2e3]])
    params = actuation_parameters("brakes", chain, b, np.zeros(2), np.array([0.0, 0.0, 1.0]))
    state = initial_actuation_state(params)
    p, st = params[0], state[0]
    dt, applied = 0.001, np.zeros(3)
    rng = np.random.default_rng(5)
    before = st["brakes"].copy()
    for k in range(6000):
        command = np.array([0.0, 0.0, (1e9 if (k // 700) % 2 else -1e9) * rng.uniform(0.1, 1.0)])
        if k % 997 == 0:
            command[2] = np.nan
        actuation_step(p, st, command, dt, applied)
        assert np.all(st["brakes"] >= 0.0) and np.all(st["brakes"] <= chain.max_deflection)
        assert np.all(np.abs(st["brakes"] - before) <= chain.deflection_rate_per_s * dt * (1 + 1e-12))
        np.testing.assert_allclose(applied, b @ st["brakes"], rtol=1e-12, atol=1e-9)
        before = st["brakes"].copy()
    assert st["saturated_steps"] > 5000
    assert abs(applied[2]) <= 9.2e3 * chain.max_deflection + 1e-6


def test_limited_actuation_clips_and_slews():
    """The ``limited`` torque: never beyond its limit, never faster than its rate."""
    chain = load_parameter_set("heavy").brakes
    b = np.array([[0.0, 0.0], [0.0, 0.0], [-9.2e3, 9.2e3]])
    params = actuation_parameters("limited", chain, b, np.zeros(2), np.array([0.0, 0.0, 1.0]))
    p, st = params[0], initial_actuation_state(params)[0]
    assert p["torque_limit"] == pytest.approx(9.2e3)
    assert p["torque_rate_limit"] == pytest.approx(2 * 9.2e3 * chain.deflection_rate_per_s)
    applied, last = np.zeros(3), np.zeros(3)
    for k in range(3000):
        actuation_step(p, st, np.full(3, 1e8 if k < 1500 else -1e8), 0.001, applied)
        assert np.all(np.abs(applied) <= p["torque_limit"] + 1e-9)
        assert np.all(np.abs(applied - last) <= p["torque_rate_limit"] * 0.001 * (1 + 1e-12))
        last = applied.copy()


def test_limited_default_is_the_brakes_own_envelope():
    """The brakes themselves, asked for +inf then -inf torque: their largest yaw moment is the
    ``limited`` default limit, and their fastest change (the reversal, one brake released while the
    other is pulled, both at full speed: 9.2e3 N m/s on the heavy set) is its default rate, not the
    4.6e3 N m/s of one brake moving alone."""
    chain = load_parameter_set("heavy").brakes
    b = np.array([[3.9e3, -3.9e3], [0.0, 0.0], [-9.2e3, 9.2e3]])
    weights = np.array([0.0, 0.0, 1.0])
    brakes = actuation_parameters("brakes", chain, b, np.zeros(2), weights)
    p, st = brakes[0], initial_actuation_state(brakes)[0]
    applied, yaw = np.zeros(3), []
    for k in range(6000):
        actuation_step(p, st, np.array([0.0, 0.0, 1e8 if k < 3000 else -1e8]), 0.001, applied)
        yaw.append(applied[2])
    fastest = float(np.abs(np.diff(yaw)).max()) / 0.001
    limited = actuation_parameters("limited", chain, b, np.zeros(2), weights)[0]
    assert limited["torque_limit"] == pytest.approx(max(np.abs(yaw)), rel=1e-9)
    assert limited["torque_rate_limit"] == pytest.approx(fastest, rel=1e-6)
    assert fastest == pytest.approx(2 * 9.2e3 * chain.deflection_rate_per_s, rel=1e-9)
    # a given limit is reversed in the chain's full-travel time, as the brakes reverse theirs
    given = actuation_parameters("limited", chain, b, np.zeros(2), weights, torque_limit_Nm=1e5)[0]
    assert given["torque_rate_limit"] == pytest.approx(2 * 1e5 * chain.deflection_rate_per_s)


def test_plant_receives_the_applied_torque_and_the_smdo_sees_it():
    """A closed loop on the 9-DOF under brakes: each step the moment the canopy's aerodynamics make of
    the deflections (at the step's state) equals the applied torque the law was told of, and the
    law's memory of its last torque (what the SMDO (9) integrates) is that applied torque, not the
    (far larger) command."""
    scenario = load_scenario("demo_realtime").with_actuation("brakes").with_duration(0.3)
    blocks = build_run(scenario, "fpbsmc", True)
    stage, plant, control = blocks.actuator, blocks.plant, blocks.control
    assert isinstance(plant, NineDofPlant)
    model = plant.model
    checked = 0
    original = stage.deliver

    def deliver(t, commanded):
        x, time = plant.state.copy(), plant.time
        delivered = original(t, commanded)
        made = np.subtract(
            canopy_moment(time, x, plant.brakes, model.record[()], model.panels),
            canopy_moment(time, x, model.brakes, model.record[()], model.panels),
        )
        np.testing.assert_allclose(made, stage.applied, rtol=1e-9, atol=1e-6)
        np.testing.assert_array_equal(control.state[0]["previous_torque"], stage.applied)
        nonlocal checked
        checked += 1
        return delivered

    stage.deliver = deliver
    result = simulate_blocks(blocks, scenario.steps, scenario.scenario.step_s)
    assert checked == scenario.steps
    assert np.abs(result.commanded_torque[:, 2]).max() > 10 * np.abs(result.applied[:, 2]).max()
    assert np.abs(result.applied[:, 2]).max() > 0


def test_second_order_under_brakes_gets_the_trim_effectiveness_torque():
    """On the second-order plant the applied torque is the trim effectiveness times the deflections;
    it is what the plant is stepped with when no fault acts."""
    scenario = load_scenario("iv_b1_no_faults").with_actuation("brakes").with_duration(0.2)
    blocks = build_run(scenario, "fpbsmc", False)
    result = simulate_blocks(blocks, scenario.steps, scenario.scenario.step_s)
    np.testing.assert_allclose(result.delivered_torque, result.applied, rtol=1e-12, atol=1e-9)
    assert np.abs(result.applied).max() <= 9.3e3


def test_actuation_needs_a_brake_chain(tmp_path):
    """A scenario asking for brakes on a parameter set with no ``[brakes]`` is refused at load,
    naming the file and field."""
    params = tmp_path / "nobrakes.toml"
    text = (PARAMS_DIR / "heavy.toml").read_text()
    params.write_text(text.split("\n[brakes]")[0])
    scenario = tmp_path / "s.toml"
    scenario.write_text(
        '[scenario]\nname = "s"\nexperiment = "x"\ntitle = "t"\nduration_s = 1.0\n'
        f'[plant]\nparameter_set = "{params}"\n[reference]\nkind = "sinusoid"\namplitude_rad = 0.1\n'
        'frequency_rad_s = 1.0\n[actuator]\nkind = "brakes"\n'
    )
    with pytest.raises(ConfigError, match="actuator.kind"):
        load_scenario(scenario)


@pytest.mark.parametrize(
    ("name", "kind"),
    [("iv_b2_fault_c", "brakes"), ("iv_b2_fault_c", "limited"), ("demo_realtime", "brakes")],
)
def test_batch_member_equals_the_scalar_run_under_limited_actuation(name, kind):
    """The batch's actuation is the scalar stage's: same applied torque, same attitude, same metrics."""
    from hil.sim.batch import BatchCase, BatchSimulator, simulate_case
    from hil.sim.metrics import compute_metrics

    scenario = load_scenario(name).with_actuation(kind).with_duration(0.5)
    case = BatchCase(scenario, "fpbsmc", True)
    batch = BatchSimulator([case], record=True).run()
    scalar = simulate_case(case)
    member = batch.member(0)
    np.testing.assert_allclose(member.applied, scalar.applied, rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(member.attitude, scalar.attitude, rtol=1e-9, atol=1e-12)
    metrics = compute_metrics(scenario, scalar)
    for key in ("peak_error_rad", "peak_applied_torque_Nm", "final_error_rad"):
        assert batch.metrics[0][key] == pytest.approx(metrics[key], rel=1e-9)
    assert batch.metrics[0]["actuation"] == kind
    assert metrics["peak_applied_torque_Nm"] < metrics["peak_torque_Nm"] / 10


@pytest.mark.bench
def test_lockstep_bench_flies_the_nine_dof_by_its_brakes(tmp_path):
    """The lockstep bench over UDP with ``[actuator] kind = "brakes"``: the plant maps each received
    torque to the brakes, so what it applies never exceeds what the brakes make at trim (the law asks
    for far more), and the tracking figures are reported."""
    from hil.bench.launcher import run_bench
    from hil.bench.options import BenchOptions

    summary = run_bench(
        BenchOptions(scenario="demo_brakes", duration=0.4, mode="lockstep", out=str(tmp_path), record=False)
    )
    plant = np.load(tmp_path / "plant.npz")
    assert summary["steps"] == 400 and summary["missed_frames"] == 0
    yaw = np.abs(plant["applied"][:, 2])
    assert 0 < yaw.max() <= 9.3e3 * 1.05  # the heavy canopy's full brake, ~9.2e3 N m at trim
    assert np.isfinite(plant["truth"]).all()
    assert summary["tracking"]["peak_error_rad"] > 0
    # the summary's applied torque is what the plant applied, not the law's command
    tracking = summary["tracking"]
    assert tracking["peak_applied_torque_Nm"] == pytest.approx(np.abs(plant["applied"]).max())
    assert tracking["peak_torque_Nm"] > 10 * tracking["peak_applied_torque_Nm"]


def test_scaled_vehicle_flies_by_its_servos():
    """The scaled set's servo chain on its 9-DOF: the brakes stay in their travel and the applied yaw
    torque is of the order of what they make (192 N m at trim; up to 1.8 times that here, as the
    saturated turn steepens and the airspeed grows), far below the law's command."""
    from dataclasses import replace

    base = load_scenario("demo_brakes").with_duration(2.0)
    scenario = replace(base, plant=replace(base.plant, parameter_set="scaled"))
    blocks = build_run(scenario, "fpbsmc", True)
    result = simulate_blocks(blocks, scenario.steps, scenario.scenario.step_s)
    yaw = np.abs(result.applied[:, 2])
    assert 50 < yaw.max() <= 192 * 2.5
    assert np.abs(result.commanded_torque[:, 2]).max() > 100 * yaw.max()
    assert 0.1 < blocks.plant.brakes.max() <= 1.0 and blocks.plant.brakes.min() >= 0.0


def test_the_brakes_figures_at_trim_are_the_coefficients_turned_by_the_rigging():
    """`hil model check` prints what the docs quote: ``q S b Cnda`` (9.56e3 N m on the heavy set,
    canopy axes) and the rigged moment one brake makes about the body's yaw axis (9.2e3 N m), the canopy-axis
    yaw and roll moments turned by the rigging angle; the ``limited`` defaults are that moment and
    twice its one-brake rate."""
    import math

    from hil.studies.model_check import trim_report

    params = load_parameter_set("heavy")
    figures = trim_report("heavy", brakes=())["brakes"]
    aero, rig = params.canopy.aerodynamics, math.radians(params.canopy.rigging_angle_deg)
    yaw_canopy, roll_canopy = figures["q_S_b_Nm"] * aero.Cnda, figures["q_S_b_Nm"] * aero.Clda
    assert figures["q_S_b_Cnda_Nm"] == pytest.approx(9.56e3, rel=2e-3)
    yaw_body = -math.sin(rig) * roll_canopy + math.cos(rig) * yaw_canopy
    assert figures["effectiveness_Nm"][2][1] == pytest.approx(yaw_body, rel=1e-6)
    assert figures["effectiveness_Nm"][2][1] == pytest.approx(9.2e3, rel=2e-3)
    assert figures["yaw_torque_limit_Nm"] == pytest.approx(yaw_body, rel=1e-6)
    assert figures["yaw_torque_rate_Nm_s"] == pytest.approx(
        2 * yaw_body * params.brakes.deflection_rate_per_s
    )
