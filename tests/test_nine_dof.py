"""The 9-DOF model (paper (1)): steady glide, joint constraint, conservation laws, turns, published
figures, wind, and the Fig. 5 comparison with the second-order model."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from hil.config.parameters import load_parameter_set, trim_state
from hil.config.scenario import load_scenario
from hil.core.plants import nine_dof_kernel as kernel
from hil.core.plants.nine_dof import (
    Gust,
    NineDofModel,
    NineDofOptions,
    NineDofPlant,
    find_trim,
    glide_quantities,
)
from hil.sim.simulator import simulate
from hil.studies.model_check import compare_models, torque_at


def model(name: str, **options) -> NineDofModel:
    return NineDofModel(load_parameter_set(name), NineDofOptions(**options))


@pytest.mark.parametrize("name", ["heavy", "scaled"])
def test_steady_glide_matches_the_analytic_glide(name):
    """Single-point aerodynamics, no wind, brakes off: at trim nothing rotates and the canopy and
    the substage fly at one velocity, so the force balance of the analytic glide holds exactly:
    ``tan(gamma) = CD_total/CL`` and ``V = sqrt(2 m g cos(gamma)/(rho S CL))``."""
    m = model(name, panels=0)
    x = find_trim(m)
    residual = np.abs(m.derivative(0.0, x, np.zeros(3))[9:]).max()
    assert residual < 1e-4, "the trim search did not settle"
    q = glide_quantities(m, x)
    assert q["glide_ratio"] == pytest.approx(q["analytic_glide_ratio"], rel=0.02)
    assert q["airspeed_m_s"] == pytest.approx(q["analytic_airspeed_m_s"], rel=0.02)
    assert q["sink_rate_m_s"] == pytest.approx(q["analytic_sink_rate_m_s"], rel=0.02)
    # and it is a glide: forward, descending, lift-dominated
    assert 2.0 < q["glide_ratio"] < 15.0 and q["sink_rate_m_s"] > 0


def test_scaled_set_reproduces_the_published_glide_ratio():
    """Montalvo & Costello 2015: glide ratio about 8 at 3.5 deg incidence. Our scaled set (single
    point, their per-panel polar, rigging -3.5 deg) gives 8.5; the tolerance is +-10 % because the
    published figure is itself "about 8" and thickness, arc and pitch-moment data are not
    published (docs/parameters-scaled.md)."""
    q = glide_quantities(model("scaled", panels=0), find_trim(model("scaled", panels=0)))
    assert q["glide_ratio"] == pytest.approx(8.0, rel=0.10)
    # a trim of a few degrees' canopy incidence, as for a ram-air canopy in a full glide
    assert 2.0 < q["alpha_canopy_deg"] < 10.0


def _energy_and_impulse(m: NineDofModel, x: np.ndarray) -> tuple[float, np.ndarray]:
    """Total mechanical energy (bodies, apparent mass and inertia, gravity) and linear impulse."""
    sc = m.parameters[()]
    m_b, m_p, m_w, g = sc.mass_substage, sc.mass_parafoil, sc.mass_parafoil_structure, sc.gravity
    tp = kernel.direction_cosines(*x[3:6])
    tb = kernel.direction_cosines(*x[6:9])
    vc, wp, wb = x[9:12], x[12:15], x[15:18]
    vp_body = tp @ vc + np.cross(wp, m.r_p)
    vb_body = tb @ vc + np.cross(wb, m.r_b)
    kinetic = 0.5 * (
        m_b * vb_body @ vb_body
        + wb @ m.inertia_b @ wb
        + m_p * vp_body @ vp_body
        + vp_body @ m.apparent_mass @ vp_body
        + wp @ m.inertia_p @ wp
    )
    z_b = x[2] + (tb.T @ m.r_b)[2]
    z_p = x[2] + (tp.T @ m.r_p)[2]
    potential = -g * (m_b * z_b + m_w * z_p)  # z is down
    impulse = m_b * tb.T @ vb_body + m_p * tp.T @ vp_body + tp.T @ (m.apparent_mass @ vp_body)
    return kinetic + potential, impulse


def test_energy_and_horizontal_impulse_are_conserved_without_aerodynamics():
    """Aerodynamics, wind and the joint spring-damper off: only gravity (conservative) and the
    ideal joint (no work) act. Energy including the apparent mass' kinetic energy is conserved,
    and so is the horizontal linear impulse (bodies plus fluid), gravity being vertical."""
    m = model("heavy", aerodynamics=False, joint_stiffness_N_m_rad=0.0, joint_damping_N_m_s_rad=0.0)
    x = np.zeros(18)
    x[3:6] = [0.2, -0.1, 0.3]
    x[6:9] = [-0.1, 0.15, -0.2]
    x[9:12] = [12.0, 1.0, 2.0]
    x[12:15] = [0.3, -0.2, 0.4]
    x[15:18] = [-0.5, 0.4, 0.6]
    e0, p0 = _energy_and_impulse(m, x)
    energies, impulses = [], []
    for _ in range(50):
        x = m.run(0.0, x, 0.001, 100)
        e, p = _energy_and_impulse(m, x)
        energies.append(e)
        impulses.append(p)
    scale = abs(e0) + 1.0
    assert max(abs(e - e0) for e in energies) / scale < 1e-7
    horizontal = np.array(impulses)[:, :2]
    assert np.abs(horizontal - p0[:2]).max() / np.linalg.norm(p0) < 1e-7
    # the check is sensitive: the vertical impulse is not conserved (gravity), so it moved
    assert abs(impulses[-1][2] - p0[2]) / np.linalg.norm(p0) > 1e-3


def test_joint_constraint_holds_over_a_long_run():
    """The substage's own Newton law (weight, drag and the solved joint force F_C), integrated on
    its own, gives the velocity of its CG; the 18-state model gives it from the joint's velocity
    and the substage's rotation. Both must agree to integration accuracy over 60 s of a turning,
    gusty flight: this fails if the 12x12 system's rows or F_C are wrong."""
    m = model(
        "heavy",
        brakes=[0.0, 0.4],
        gust=Gust(amplitude_m_s=[3.0, 2.0, 0.0], start_s=5.0, duration_s=10.0),
    )
    x = trim_state("heavy")
    dt, steps = 0.001, 60_000
    sc = m.parameters[()]
    m_b, g, rho = sc.mass_substage, sc.gravity, sc.air_density

    def cg_velocity(state):
        tb = kernel.direction_cosines(*state[6:9])
        return state[9:12] + tb.T @ np.cross(state[15:18], m.r_b)

    def cg_acceleration(t, state):
        z, _ = m.accelerations(t, state, np.zeros(3))
        tb = kernel.direction_cosines(*state[6:9])
        wind, _ = kernel.wind_at(t, sc)
        vb = tb @ (state[9:12] - wind) + np.cross(state[15:18], m.r_b)
        drag = -0.5 * rho * sc.payload_drag * np.linalg.norm(vb) * vb
        return (m_b * g * np.array([0.0, 0.0, 1.0]) + tb.T @ drag + z[9:12]) / m_b

    v_newton = cg_velocity(x)
    a_prev = cg_acceleration(0.0, x)
    worst = 0.0
    t = 0.0
    for _ in range(steps):
        x = m.step(t, x, np.zeros(3), dt)
        t += dt
        a_next = cg_acceleration(t, x)
        v_newton = v_newton + 0.5 * dt * (a_prev + a_next)
        a_prev = a_next
        worst = max(worst, float(np.abs(v_newton - cg_velocity(x)).max()))
    assert worst < 1e-4  # m/s, against a speed of 13 m/s and a gust of 3.6 m/s
    assert abs(math.degrees(x[8])) > 10.0  # it did turn


@pytest.mark.parametrize("name", ["heavy", "scaled"])
@pytest.mark.parametrize("brake", [0.25, 0.5])
def test_steady_turn_is_coordinated(name, brake):
    """A steady right-brake turn: ``dpsi/dt = g tan(phi)/V`` with the substage's roll (it hangs
    along gravity plus centripetal acceleration) and the horizontal speed; within 3 %."""
    m = model(name, brakes=[0.0, brake])
    x = find_trim(m)
    q = glide_quantities(m, x)
    speed = math.hypot(x[9], x[10])
    predicted = math.degrees(9.80665 * math.tan(math.radians(q["roll_substage_deg"])) / speed)
    assert q["turn_rate_deg_s"] > 0.1  # right brake turns right (positive yaw rate, NED)
    assert q["turn_rate_deg_s"] == pytest.approx(predicted, rel=0.03)


def test_constant_wind_shifts_ground_velocity_not_airspeed():
    """A steady wind carries the trimmed glide: relative to the air mass it is the calm glide
    (same airspeed, horizontal air speed and sink). The heading relative to the air may differ
    (weathercocking with Cnb = 0 is neutral), so only heading-free quantities are compared."""
    wind = np.array([-5.0, 2.0, 0.0])
    calm = find_trim(model("heavy"))
    windy_model = model("heavy", wind_m_s=wind.tolist())
    windy = find_trim(windy_model)
    relative = windy[9:12] - wind
    assert math.hypot(*relative[:2]) == pytest.approx(math.hypot(*calm[9:11]), rel=1e-4)
    assert relative[2] == pytest.approx(calm[11], rel=1e-4)
    assert math.hypot(*(windy[9:11] - calm[9:11])) > 1.0  # the ground track did change
    assert glide_quantities(windy_model, windy)["airspeed_m_s"] == pytest.approx(
        glide_quantities(model("heavy"), calm)["airspeed_m_s"], rel=1e-4
    )


def test_multi_panel_canopy_glides_and_turns_the_right_way():
    """Scaled set with 8 panels (the published per-panel polar): a symmetric glide with no roll or
    yaw, a glide ratio in the ram-air range, and a right turn on the right brake."""
    m = model("scaled", panels=8)
    q = glide_quantities(m, find_trim(m))
    assert abs(q["roll_parafoil_deg"]) < 1e-6 and abs(q["turn_rate_deg_s"]) < 1e-6
    assert 5.0 < q["glide_ratio"] < 12.0
    turning = model("scaled", panels=8, brakes=[0.0, 0.5])
    assert glide_quantities(turning, find_trim(turning))["turn_rate_deg_s"] > 0.5


def test_initial_yaw_response_matches_the_second_order_inertia():
    """Before damping and the joint matter, a yaw torque accelerates the canopy by tau / J_zz; the
    second-order model uses Ip_zz = 3.95e4 kg m^2. They agree to 30 % (the rigging angle mixes the
    apparent roll inertia into J_zz: 4.97e3 against 3.79e3 for the apparent part)."""
    params = load_parameter_set("heavy")
    plant = NineDofPlant(NineDofModel(params), trim_state("heavy"))
    z, _ = plant.model.accelerations(0.0, plant.state, np.array([0.0, 0.0, 2e4]))
    z0, _ = plant.model.accelerations(0.0, plant.state, np.zeros(3))
    yaw_acceleration = z[5] - z0[5]
    expected = 2e4 / params.effective_parafoil_inertia()[2, 2]
    assert yaw_acceleration == pytest.approx(expected, rel=0.3)


def test_nine_dof_plant_runs_in_the_closed_loop():
    scenario = load_scenario("iv_a1_model_check").with_duration(1.0)
    result = simulate(scenario, "fpbsmc", True)
    assert np.isfinite(result.attitude).all()
    assert np.abs(result.error[:, 2]).max() < 0.05
    # only yaw is actuated ("tracked" control axes); the true D includes the model mismatch
    assert np.all(result.commanded_torque[:, :2] == 0.0)
    assert np.abs(result.lumped_disturbance[100:, 2]).max() > 0.0


def test_torque_profile_is_piecewise_constant():
    profile = [[0.0, 0.0, 0.0, 1.0], [2.0, 0.0, 0.0, -1.0], [4.0, 0.0, 0.0, 0.0]]
    assert torque_at(profile, 1.999)[2] == 1.0
    assert torque_at(profile, 2.0)[2] == -1.0
    assert torque_at(profile, 9.0)[2] == 0.0


def test_fig5_model_check():
    """IV-A1 / Fig. 5. Closed loop, the FPBSMC + SMDO yaw on the 9-DOF model stays within 1e-3 rad
    RMS of the second-order model's (stated bound). Open loop, the two models are not consistent
    on the heavy set: the canopy's aerodynamic yaw damping (Cnr) and the joint spring stop the
    9-DOF yaw while the undamped second-order model keeps turning. The test pins both findings so
    that a change in either is seen."""
    scenario = load_scenario("iv_a1_model_check")
    scenario = replace(scenario, scenario=replace(scenario.scenario, duration_s=4.0))
    numbers = compare_models(scenario)["numbers"]
    assert numbers["closed_loop"]["rms_difference_rad"] < 1e-3
    assert numbers["closed_loop"]["consistent"]
    open_loop = numbers["open_loop"]
    assert open_loop["nine_dof_peak_rad"] > 0.05  # the 9-DOF canopy did turn
    assert open_loop["nine_dof_peak_rad"] < 0.5 * open_loop["second_order_peak_rad"]
    assert not open_loop["consistent"]
