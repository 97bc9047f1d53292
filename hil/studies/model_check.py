"""IV-A1 (Fig. 5) and `hil model check`: the 9-DOF model against the second-order one, and its trim.

:func:`compare_models` feeds the same inputs to both plant models of a scenario. Open loop: the
scenario's ``[model_check] torque_profile`` on the parafoil. Closed loop: the scenario's first
(controller, observer) case on each model. Yaw is compared relative to its initial value; the RMS
difference is judged against ``consistent_fraction`` of the second-order model's peak excursion.

:func:`trim_report` settles the 9-DOF model of a parameter set into steady glide and steady turns
and sets the analytic steady-glide prediction beside the simulated trim.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np

from hil.config.parameters import load_parameter_set
from hil.config.scenario import Scenario, build_plant, build_run, cases
from hil.core.plants.nine_dof import NineDofModel, NineDofOptions, find_trim, glide_quantities
from hil.sim.simulator import SimulationResult, simulate_blocks

MODELS = ("second_order", "nine_dof")


def torque_at(profile: list[list[float]], t: float) -> np.ndarray:
    """Piecewise-constant torque of ``[start_s, roll, pitch, yaw]`` rows (zero before the first)."""
    torque = np.zeros(3)
    for row in profile:
        if t >= row[0]:
            torque = np.asarray(row[1:], float)
    return torque


def _open_loop(scenario: Scenario, model: str) -> tuple[np.ndarray, np.ndarray]:
    plant = build_plant(scenario, model)
    plant.reset()
    h, steps = scenario.scenario.step_s, scenario.steps
    assert scenario.model_check is not None, "compare_models runs only scenarios with [model_check]"
    profile = scenario.model_check.torque_profile
    time = np.arange(steps) * h
    attitude = np.zeros((steps, 3))
    for k, t in enumerate(time):
        attitude[k] = plant.measurement().attitude
        plant.step(torque_at(profile, t), h)
    return time, attitude


def _closed_loop(scenario: Scenario, model: str) -> SimulationResult:
    """The first case on ``model``, built for that model (its ``[actuator]`` stage, e.g. the brakes'
    allocation at the 9-DOF state, acts on the plant that is stepped)."""
    controller, observer = cases(scenario)[0]
    kind = cast(Literal["second_order", "nine_dof"], model)
    on_model = replace(scenario, plant=replace(scenario.plant, model=kind))
    blocks = build_run(on_model, controller, observer)
    return simulate_blocks(blocks, scenario.steps, scenario.scenario.step_s, scenario.scenario.name)


def _compare(yaw_second: np.ndarray, yaw_nine: np.ndarray, fraction: float) -> dict:
    difference = yaw_nine - yaw_second
    rms = float(np.sqrt(np.mean(difference**2)))
    excursion = float(np.abs(yaw_second).max())
    return {
        "rms_difference_rad": rms,
        "max_difference_rad": float(np.abs(difference).max()),
        "second_order_peak_rad": excursion,
        "nine_dof_peak_rad": float(np.abs(yaw_nine).max()),
        "relative_rms": rms / excursion if excursion > 0 else float("inf"),
        "consistent": bool(rms <= fraction * excursion),
    }


def compare_models(scenario: Scenario) -> dict:
    """Both comparisons of IV-A1; returns numbers and the series for the figure."""
    if scenario.model_check is None:
        raise ValueError(f"{scenario.source_path}: scenario has no [model_check] table")
    fraction = scenario.model_check.consistent_fraction
    series: dict[str, dict[str, np.ndarray]] = {"open_loop": {}, "closed_loop": {}}
    time = None
    for model in MODELS:
        time, attitude = _open_loop(scenario, model)
        series["open_loop"][model] = attitude[:, 2] - attitude[0, 2]
        result = _closed_loop(scenario, model)
        series["closed_loop"][model] = result.attitude[:, 2]
        series["closed_loop"]["reference"] = result.reference[:, 2]
    numbers = {
        kind: _compare(series[kind]["second_order"], series[kind]["nine_dof"], fraction)
        for kind in ("open_loop", "closed_loop")
    }
    return {"time": time, "series": series, "numbers": numbers, "consistent_fraction": fraction}


def model_check_figure(scenario: Scenario, comparison: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = comparison["time"]
    fig, axes = plt.subplots(2, 2, figsize=(12, 7), sharex=True)
    for col, kind in enumerate(("open_loop", "closed_loop")):
        s, n = comparison["series"][kind], comparison["numbers"][kind]
        ax = axes[0, col]
        if kind == "closed_loop":
            ax.plot(t, s["reference"], "k:", lw=1, label="reference")
        ax.plot(t, s["second_order"], label="second-order model (3)")
        ax.plot(t, s["nine_dof"], "--", label="9-DOF model (1)")
        ax.set_ylabel("yaw (rad)")
        title = "open loop: torque doublet" if kind == "open_loop" else "closed loop: FPBSMC + SMDO"
        ax.set_title(
            f"{title}\nRMS diff {n['rms_difference_rad']:.3g} rad ({100 * n['relative_rms']:.0f} % of peak)"
        )
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        axes[1, col].plot(t, s["nine_dof"] - s["second_order"], color="C3")
        axes[1, col].set_ylabel("9-DOF − second-order (rad)")
        axes[1, col].set_xlabel("t (s)")
        axes[1, col].grid(alpha=0.3)
    fig.suptitle(scenario.scenario.title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def brake_figures(params: Any, model: NineDofModel, x: np.ndarray, airspeed_m_s: float) -> dict:
    """What the brakes make at the trim ``x``: ``q S b`` and ``q S b Cnda`` (the coefficient model's
    yaw moment of full asymmetric deflection, in canopy axes), ``B`` (3 x 2, N m per unit
    deflection, in the parafoil's body axes, the rigging angle turning part of the canopy-axis
    roll and yaw moments into each other: the *rigged* moment the laws' yaw axis feels) and the
    ``limited`` actuation's defaults (:func:`hil.core.actuation.brake_envelope`)."""
    from hil.core.actuation import brake_effectiveness, brake_envelope

    b = np.zeros((3, 2))
    brake_effectiveness(0.0, x, model.brakes, model.record[()], model.panels, b)
    canopy = params.canopy
    q_s_b = 0.5 * params.environment.air_density_kg_m3 * airspeed_m_s**2 * canopy.area_m2 * canopy.span_m
    figures: dict[str, Any] = {
        "q_S_b_Nm": float(q_s_b),
        "q_S_b_Cnda_Nm": float(q_s_b * canopy.aerodynamics.Cnda),
        "effectiveness_Nm": b.tolist(),
    }
    if params.brakes is not None:
        limit, rate = brake_envelope(b, params.brakes, np.array([0.0, 0.0, 1.0]))
        figures |= {"yaw_torque_limit_Nm": limit, "yaw_torque_rate_Nm_s": rate}
    return figures


def trim_report(
    parameter_set: str, panels: int | None = None, brakes: Sequence[float] = (0.1, 0.25, 0.5)
) -> dict:
    """Steady glide and steady right turns of the 9-DOF model, with the analytic prediction."""
    params = load_parameter_set(parameter_set)
    base = NineDofOptions(panels=panels)
    model = NineDofModel(params, base)
    x = find_trim(model)
    residual = float(np.abs(model.derivative(0.0, x, np.zeros(3))[9:]).max())
    glide = glide_quantities(model, x)
    report: dict[str, Any] = {
        "parameter_set": parameter_set,
        "panels": int(model.parameters["panels"]),
        "effective_parafoil_inertia_kg_m2": np.diag(params.effective_parafoil_inertia()).tolist(),
        "glide": {k: float(v) for k, v in glide.items()},
        "glide_residual": residual,
        "turns": [],
    }
    report["brakes"] = brake_figures(params, model, x, glide["airspeed_m_s"])
    gravity = params.environment.gravity_m_s2
    for brake in brakes:
        turn_model = NineDofModel(params, replace(base, brakes=[0.0, float(brake)]))
        xt = find_trim(turn_model)
        q = glide_quantities(turn_model, xt)
        speed = float(np.hypot(xt[9], xt[10]))
        predicted = np.degrees(gravity * np.tan(np.radians(q["roll_substage_deg"])) / speed)
        report["turns"].append(
            {
                "right_brake": float(brake),
                "turn_rate_deg_s": float(q["turn_rate_deg_s"]),
                "coordinated_turn_rate_deg_s": float(predicted),
                "roll_substage_deg": float(q["roll_substage_deg"]),
                "roll_parafoil_deg": float(q["roll_parafoil_deg"]),
                "airspeed_m_s": float(q["airspeed_m_s"]),
                "sink_rate_m_s": float(q["sink_rate_m_s"]),
            }
        )
    return report
