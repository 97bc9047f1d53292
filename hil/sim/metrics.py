"""Tracking metrics of a run (the fields of ``summary.json``).

All metrics are on the scenario's controlled axes. The *prescribed bound* is the FPBSMC's funnel
``F(t)`` of the scenario's gains (paper (25)-(26)) for every controller, so that all are judged
against the same boundary, as in the paper's figures.
"""

from __future__ import annotations

import numpy as np

from hil.config.scenario import Scenario
from hil.core.performance import bound_limits
from hil.sim.simulator import SimulationResult


def prescribed_bounds(scenario: Scenario, result: SimulationResult) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper error bounds ``(-lo F, hi F)`` per step and axis, paper (25)."""
    gains = scenario.gains.fpbsmc
    value = np.asarray(gains.performance(result.time).value)[:, None]
    upper_branch = result.error[0] >= 0.0
    lo, hi = bound_limits(upper_branch, gains.sigma)
    return -lo * value, hi * value


def outside_bound(scenario: Scenario, result: SimulationResult) -> np.ndarray:
    """Per step: is the error of any controlled axis outside the prescribed bound (25)-(34)?"""
    mask = scenario.axes_mask.astype(bool)
    error = result.error[:, mask]
    lower, upper = prescribed_bounds(scenario, result)
    return ((error < lower[:, mask]) | (error > upper[:, mask])).any(axis=1)


def compute_metrics(scenario: Scenario, result: SimulationResult) -> dict:
    mask = scenario.axes_mask.astype(bool)
    h = scenario.scenario.step_s
    t = result.time
    error = result.error[:, mask]
    magnitude = np.abs(error).max(axis=1)
    outside = outside_bound(scenario, result)
    tf = scenario.gains.fpbsmc.Tf
    after_tf = t >= tf
    window = t >= t[-1] - scenario.metrics.final_window_s
    band = scenario.metrics.settle_band_rad or scenario.gains.fpbsmc.P_Tf
    unsettled = np.nonzero(magnitude > band)[0]
    if unsettled.size == 0:
        settling = 0.0
    elif unsettled[-1] == len(t) - 1:
        settling = None  # never settled inside the band
    else:
        settling = float(t[unsettled[-1] + 1])
    onset = min(
        (f.start_s for f in scenario.faults if f.efficiency < 1 or f.bias_amplitude_Nm or f.bias_offset_Nm),
        default=None,
    )
    after_onset = t >= onset if onset is not None else np.zeros_like(t, dtype=bool)
    metrics = {
        "scenario": scenario.scenario.name,
        "experiment": scenario.scenario.experiment,
        "controller": result.controller,
        "smdo": bool(result.observer),
        "duration_s": float(t[-1] + h),
        "peak_error_rad": float(magnitude.max()),
        "fault_onset_s": onset,
        "peak_error_after_onset_rad": float(magnitude[after_onset].max()) if after_onset.any() else None,
        "peak_error_after_tf_rad": float(magnitude[after_tf].max()) if after_tf.any() else None,
        "P0_rad": scenario.gains.fpbsmc.P0,
        "rms_error_after_tf_rad": float(np.sqrt(np.mean(error[after_tf] ** 2))) if after_tf.any() else None,
        "final_error_rad": float(magnitude[window].max()),
        "settle_band_rad": band,
        "settling_time_s": settling,
        "time_outside_bound_s": float(outside.sum() * h),
        "time_outside_bound_after_tf_s": float((outside & after_tf).sum() * h),
        "breach_steps": int(result.breached[:, mask].any(axis=1).sum()),
        "peak_torque_Nm": float(np.abs(result.commanded_torque[:, mask]).max()),
        "finite": bool(np.isfinite(result.commanded_torque).all() and np.isfinite(result.attitude).all()),
        "disturbance_estimate_rms_error": None,
        "disturbance_estimate_relative_error": None,
        "fault_estimate_relative_error": None,
    }
    if result.observer:
        residual = (result.disturbance_estimate - result.lumped_disturbance)[:, mask]
        rms_residual = float(np.sqrt(np.mean(residual**2)))
        rms_true = float(np.sqrt(np.mean(result.lumped_disturbance[:, mask] ** 2)))
        metrics["disturbance_estimate_rms_error"] = rms_residual
        metrics["disturbance_estimate_relative_error"] = rms_residual / rms_true if rms_true > 0 else None
        # Against the fault part of D alone (D - tau_d): white noise is not observable sample by sample.
        fault_part = (result.lumped_disturbance - result.disturbance_torque)[:, mask]
        rms_fault = float(np.sqrt(np.mean(fault_part**2)))
        rms_fault_residual = float(np.sqrt(np.mean((result.disturbance_estimate[:, mask] - fault_part) ** 2)))
        metrics["fault_estimate_relative_error"] = rms_fault_residual / rms_fault if rms_fault > 0 else None
    return metrics
