"""Tracking metrics of a run (the fields of ``summary.json``), defined once.

All metrics are on the scenario's controlled axes. The *prescribed bound* is the FPBSMC's funnel
``F(t)`` of the scenario's gains (paper (25)-(26), without resets) for every controller, so that all
are judged against the same boundary, as in the paper's figures.

The definition is a compiled accumulator over the steps of a run: :func:`accumulate_tracking`
(the error, the bound, the torque) and :func:`accumulate_estimate` (the SMDO's ``D_hat`` against the
true lumped disturbance ``D``) add one step to a ``METRIC_SUMS`` record, configured by a
``METRIC_CONFIG`` record (:func:`metric_config`); :func:`metrics_from_sums` turns the sums into the
metrics dict. :func:`compute_metrics` runs it over a recorded :class:`SimulationResult`; the batch
simulator (:mod:`hil.sim.batch`) calls the same two kernels while it steps, with no per-step arrays.
"""

from __future__ import annotations

import math
from typing import Literal, get_args

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, DTypeLike, NDArray

from hil.config.scenario import Scenario
from hil.core.performance import bound_limits, finite_time_value
from hil.sim.simulator import SimulationResult

FloatArray = NDArray[np.float64]
# A run has diverged once a controlled error exceeds a full turn, or a value goes non-finite: its
# attitude is lost, whatever the numbers after that. A diverged run is never ``finite: true``.
DIVERGENCE_RAD = 2.0 * math.pi

# the measured metrics, in the order of the dict (a campaign picks its columns among them)
MetricName = Literal[
    "peak_error_rad",
    "peak_error_after_onset_rad",
    "peak_error_after_tf_rad",
    "rms_error_after_tf_rad",
    "rms_error_after_onset_rad",
    "final_error_rad",
    "settling_time_s",
    "settling_after_onset_s",
    "time_outside_bound_s",
    "time_outside_bound_after_tf_s",
    "breach_steps",
    "funnel_resets",
    "first_breach_s",
    "peak_torque_Nm",
    "peak_applied_torque_Nm",
    "diverged_at_s",
    "finite",
    "disturbance_estimate_rms_error",
    "disturbance_estimate_relative_error",
    "fault_estimate_relative_error",
]
METRIC_NAMES: tuple[MetricName, ...] = get_args(MetricName)
# the error metrics a diverged or non-finite run gets as inf, whatever its sums say: its attitude
# is lost from ``diverged_at_s`` on, and a NaN compares as neither large nor small
LOST_RUN_METRICS: tuple[MetricName, ...] = tuple(
    name
    for name in METRIC_NAMES
    if name
    not in ("breach_steps", "funnel_resets", "first_breach_s", "peak_torque_Nm", "peak_applied_torque_Nm",
            "diverged_at_s", "finite")
)  # fmt: skip

# what the accumulator needs to know of a run
METRIC_CONFIG = np.dtype(
    [
        ("axes_mask", np.float64, (3,)),  # the controlled axes
        ("initial_width", np.float64),  # F0 = P0 of F(t) (26)
        ("final_width", np.float64),  # F_Tf = P_Tf
        ("settling_time", np.float64),  # Tf
        ("shape", np.float64),  # v
        ("sigma", np.float64),  # the lower side of the bound (25)
        ("settle_band", np.float64),  # settled: every controlled error inside this band
        ("fault_onset", np.float64),  # the first faulty segment's start (inf: none)
        ("final_window_start", np.float64),  # the final error is the peak from this time on
    ],
    align=True,
)

# the sums of the steps so far
METRIC_SUMS = np.dtype(
    [
        ("steps", np.int64),
        ("last_time", np.float64),
        ("upper_branch", np.uint8, (3,)),  # the bound's branch per axis, by the sign of the first error
        ("peak_error", np.float64),
        ("peak_error_after_onset", np.float64),
        ("steps_after_onset", np.int64),
        ("squared_error_after_onset", np.float64),
        ("unsettled_after_onset", np.bool_),  # left the settle band at or after the fault onset
        ("peak_error_after_tf", np.float64),
        ("squared_error_after_tf", np.float64),
        ("steps_after_tf", np.int64),
        ("final_error", np.float64),
        ("unsettled_now", np.bool_),  # the last step was outside the settle band
        ("ever_unsettled", np.bool_),
        ("settled_since", np.float64),  # the time of the step after the last unsettled one
        ("steps_outside", np.int64),
        ("steps_outside_after_tf", np.int64),
        ("breach_steps", np.int64),
        ("first_breach", np.float64),  # the time of the first breached step (inf: none)
        ("peak_torque", np.float64),
        ("peak_applied_torque", np.float64),
        ("nonfinite", np.bool_),
        ("diverged_at", np.float64),  # the first step whose error left DIVERGENCE_RAD (inf: never)
        ("estimate_samples", np.int64),  # axis-steps of the D_hat sums
        ("estimate_residual_sq", np.float64),  # (D_hat - D)^2
        ("disturbance_sq", np.float64),  # D^2
        ("fault_sq", np.float64),  # (D - tau_d)^2, the fault part of D
        ("fault_residual_sq", np.float64),  # (D_hat - (D - tau_d))^2
    ],
    align=True,
)


def metric_config(scenario: Scenario, last_time: float) -> np.ndarray:
    """The ``METRIC_CONFIG`` record (one-element array) of a run of ``scenario`` whose last step
    is at ``last_time``."""
    g = scenario.gains.fpbsmc
    onset = fault_onset(scenario)
    config = np.zeros(1, METRIC_CONFIG)
    c = config[0]
    c["axes_mask"] = scenario.axes_mask
    c["initial_width"], c["final_width"], c["settling_time"], c["shape"], c["sigma"] = (
        g.P0,
        g.P_Tf,
        g.Tf,
        g.v,
        g.sigma,
    )
    c["settle_band"] = settle_band(scenario)
    c["fault_onset"] = math.inf if onset is None else onset
    c["final_window_start"] = last_time - scenario.metrics.final_window_s
    return config


def initial_sums(shape: tuple[int, ...] = (1,)) -> np.ndarray:
    """``METRIC_SUMS`` of no step yet."""
    sums = np.zeros(shape, METRIC_SUMS)
    sums["first_breach"] = math.inf
    sums["diverged_at"] = math.inf
    return sums


def fault_onset(scenario: Scenario) -> float | None:
    """The start of the first segment that is a fault (``eta < 1`` or a bias), None if none."""
    return min(
        (f.start_s for f in scenario.faults if f.efficiency < 1 or f.bias_amplitude_Nm or f.bias_offset_Nm),
        default=None,
    )


def settle_band(scenario: Scenario) -> float:
    return scenario.metrics.settle_band_rad or scenario.gains.fpbsmc.P_Tf


@njit(cache=True)
def accumulate_tracking(
    config: np.record,
    sums: np.record,
    t: float,
    attitude: FloatArray,
    reference: FloatArray,
    torque: FloatArray,
    applied: FloatArray,
    breached: NDArray[np.uint8],
) -> None:
    """Add the step at ``t`` to ``sums``: the error ``attitude - reference`` against the prescribed
    bound ``-lo F(t) < e < hi F(t)`` of (25)-(26) (``F`` without resets), the settling, the
    commanded ``torque``, the ``applied`` torque (of the ``[actuator]``) and the law's ``breached``
    flags (on the controlled axes), finiteness and divergence (on every axis)."""
    mask = config.axes_mask
    if sums.steps == 0:
        for i in range(3):
            sums.upper_branch[i] = 1 if attitude[i] - reference[i] >= 0.0 else 0
    # config["shape"], not config.shape: to a type checker that is the scalar's own (empty) shape
    width = finite_time_value(
        t, config.initial_width, config.final_width, config.settling_time, config["shape"]
    )[0]
    magnitude = 0.0
    squared = 0.0
    peak_torque = 0.0
    peak_applied = 0.0
    outside = False
    breach = False
    for i in range(3):
        e = attitude[i] - reference[i]
        if not (math.isfinite(torque[i]) and math.isfinite(attitude[i])):
            sums.nonfinite = True
        if not abs(e) <= DIVERGENCE_RAD and t < sums.diverged_at:
            sums.diverged_at = t
        if mask[i] > 0:
            magnitude = max(magnitude, abs(e))
            squared += e * e
            peak_torque = max(peak_torque, abs(torque[i]))
            peak_applied = max(peak_applied, abs(applied[i]))
            upper = sums.upper_branch[i] > 0
            lo = config.sigma if upper else 1.0
            hi = 1.0 if upper else config.sigma
            outside = outside or e < -lo * width or e > hi * width
            breach = breach or breached[i] > 0
    sums.steps += 1
    sums.last_time = t
    sums.peak_error = max(sums.peak_error, magnitude)
    sums.peak_torque = max(sums.peak_torque, peak_torque)
    sums.peak_applied_torque = max(sums.peak_applied_torque, peak_applied)
    if t >= config.fault_onset:
        sums.peak_error_after_onset = max(sums.peak_error_after_onset, magnitude)
        sums.steps_after_onset += 1
        sums.squared_error_after_onset += squared
        if magnitude > config.settle_band:
            sums.unsettled_after_onset = True
    if t >= config.settling_time:
        sums.peak_error_after_tf = max(sums.peak_error_after_tf, magnitude)
        sums.squared_error_after_tf += squared
        sums.steps_after_tf += 1
        sums.steps_outside_after_tf += 1 if outside else 0
    if t >= config.final_window_start:
        sums.final_error = max(sums.final_error, magnitude)
    if magnitude > config.settle_band:
        sums.unsettled_now = True
        sums.ever_unsettled = True
    elif sums.unsettled_now:
        sums.unsettled_now = False
        sums.settled_since = t
    sums.steps_outside += 1 if outside else 0
    sums.breach_steps += 1 if breach else 0
    if breach and t < sums.first_breach:
        sums.first_breach = t


@njit(cache=True)
def accumulate_estimate(
    config: np.record, sums: np.record, estimate: FloatArray, lumped: FloatArray, disturbance: FloatArray
) -> None:
    """Add one step of the SMDO's ``estimate`` of the true lumped disturbance ``lumped`` (D), and
    of its fault part ``D - tau_d`` (``disturbance``: tau_d), on the controlled axes."""
    for i in range(3):
        if config.axes_mask[i] > 0:
            d = lumped[i]
            fault = d - disturbance[i]
            sums.estimate_residual_sq += (estimate[i] - d) ** 2
            sums.disturbance_sq += d * d
            sums.fault_sq += fault * fault
            sums.fault_residual_sq += (estimate[i] - fault) ** 2
            sums.estimate_samples += 1


@njit(cache=True)
def _accumulate_run(
    config: np.record,
    sums: np.record,
    time: FloatArray,
    attitude: FloatArray,
    reference: FloatArray,
    torque: FloatArray,
    applied: FloatArray,
    breached: NDArray[np.uint8],
    estimate: FloatArray,
    lumped: FloatArray,
    disturbance: FloatArray,
) -> None:
    """Every step of a recorded run (``estimate`` with no rows: no SMDO)."""
    for k in range(time.shape[0]):
        accumulate_tracking(
            config, sums, time[k], attitude[k], reference[k], torque[k], applied[k], breached[k]
        )
        if estimate.shape[0] > 0:
            accumulate_estimate(config, sums, estimate[k], lumped[k], disturbance[k])


def metrics_from_sums(
    scenario: Scenario, controller: str, observer: bool, sums: np.void, step_s: float
) -> dict:
    """The metrics dict of a run of ``scenario`` from its ``METRIC_SUMS`` record ``sums``.

    ``breach_steps``: steps on which the law's funnel was breached; under the ``reset`` policy each
    is a restart of the funnel (``funnel_resets``), and such a run counts as ``breached`` however
    bounded it stays. ``first_breach_s``: the first of them; a metric measured after it was
    measured on a loop whose own funnel had already given way: the metrics whose whole window lies
    after it are listed in ``after_first_breach`` (the report marks them). ``diverged_at_s``: the
    first step beyond ``DIVERGENCE_RAD`` (or non-finite); ``finite`` is false from then on.
    """
    metrics = _metrics_from_sums(scenario, controller, observer, sums, step_s)
    funnel = controller in ("fpbsmc", "pbc")
    first = float(sums["first_breach"])
    policy = getattr(scenario.gains, controller).breach_policy if funnel else None
    metrics["breached"] = bool(funnel and sums["breach_steps"] > 0)
    metrics["breach_policy"] = policy
    metrics["funnel_resets"] = int(sums["breach_steps"]) if policy == "reset" else 0
    metrics["first_breach_s"] = first if math.isfinite(first) else None
    metrics["after_first_breach"] = (
        [k for k, start in _WINDOWS.items() if _window_start(scenario, start) >= first]
        if metrics["breached"]
        else []
    )
    diverged = float(sums["diverged_at"])
    metrics["diverged_at_s"] = diverged if math.isfinite(diverged) else None
    metrics["finite"] = metrics["finite"] and not math.isfinite(diverged)
    if not metrics["finite"]:  # a lost run scores as badly as a run can: no rule may hold on it
        for key in LOST_RUN_METRICS:
            if observer or "estimate" not in key:  # no SMDO: no estimate, None
                metrics[key] = math.inf
    metrics["peak_applied_torque_Nm"] = float(sums["peak_applied_torque"])
    metrics["actuation"] = scenario.actuator.kind
    return metrics


# the window each metric is measured on: from t = 0, the fault onset, Tf, or the final window
_WINDOWS = {
    "peak_error_rad": "start",
    "peak_error_after_onset_rad": "onset",
    "peak_error_after_tf_rad": "tf",
    "rms_error_after_tf_rad": "tf",
    "final_error_rad": "final",
    "settling_time_s": "start",
    "time_outside_bound_s": "start",
    "time_outside_bound_after_tf_s": "tf",
}


def _window_start(scenario: Scenario, start: str) -> float:
    onset = fault_onset(scenario)
    return {
        "start": 0.0,
        "onset": math.inf if onset is None else onset,
        "tf": scenario.gains.fpbsmc.Tf,
        "final": scenario.scenario.duration_s - scenario.metrics.final_window_s,
    }[start]


def _metrics_from_sums(
    scenario: Scenario, controller: str, observer: bool, sums: np.void, step_s: float
) -> dict:
    """The metrics dict of a run of ``scenario`` from its ``METRIC_SUMS`` record ``sums``."""
    onset = fault_onset(scenario)
    n_axes = int(scenario.axes_mask.astype(bool).sum())
    after_tf = sums["steps_after_tf"] > 0
    if not sums["ever_unsettled"]:
        settling = 0.0
    elif sums["unsettled_now"]:
        settling = None  # never settled inside the band
    else:
        settling = float(sums["settled_since"])
    metrics = {
        "scenario": scenario.scenario.name,
        "experiment": scenario.scenario.experiment,
        "controller": controller,
        "smdo": bool(observer),
        "duration_s": float(sums["last_time"] + step_s),
        "peak_error_rad": float(sums["peak_error"]),
        "fault_onset_s": onset,
        "peak_error_after_onset_rad": float(sums["peak_error_after_onset"])
        if sums["steps_after_onset"]
        else None,
        "peak_error_after_tf_rad": float(sums["peak_error_after_tf"]) if after_tf else None,
        "P0_rad": scenario.gains.fpbsmc.P0,
        "rms_error_after_tf_rad": float(
            np.sqrt(sums["squared_error_after_tf"] / (sums["steps_after_tf"] * n_axes))
        )
        if after_tf
        else None,
        "rms_error_after_onset_rad": float(
            np.sqrt(sums["squared_error_after_onset"] / (sums["steps_after_onset"] * n_axes))
        )
        if sums["steps_after_onset"]
        else None,
        "final_error_rad": float(sums["final_error"]),
        "settle_band_rad": settle_band(scenario),
        "settling_time_s": settling,
        "settling_after_onset_s": _settling_after_onset(sums, onset),
        "time_outside_bound_s": float(sums["steps_outside"] * step_s),
        "time_outside_bound_after_tf_s": float(sums["steps_outside_after_tf"] * step_s),
        "breach_steps": int(sums["breach_steps"]),
        "peak_torque_Nm": float(sums["peak_torque"]),
        "finite": not bool(sums["nonfinite"]),
        "disturbance_estimate_rms_error": None,
        "disturbance_estimate_relative_error": None,
        "fault_estimate_relative_error": None,
    }
    count = sums["estimate_samples"]
    if observer and count > 0:
        rms_residual = float(np.sqrt(sums["estimate_residual_sq"] / count))
        rms_true = float(np.sqrt(sums["disturbance_sq"] / count))
        metrics["disturbance_estimate_rms_error"] = rms_residual
        metrics["disturbance_estimate_relative_error"] = rms_residual / rms_true if rms_true > 0 else None
        # Against the fault part of D alone (D - tau_d): white noise is not observable sample by sample.
        rms_fault = float(np.sqrt(sums["fault_sq"] / count))
        rms_fault_residual = float(np.sqrt(sums["fault_residual_sq"] / count))
        metrics["fault_estimate_relative_error"] = rms_fault_residual / rms_fault if rms_fault > 0 else None
    return metrics


def _settling_after_onset(sums: np.void, onset: float | None) -> float | None:
    """The time from the fault onset until the error enters the settle band for good: 0 if it never
    leaves it after the onset, None if it is outside at the end (or there is no fault)."""
    if onset is None or not sums["steps_after_onset"] or sums["unsettled_now"]:
        return None
    if not sums["unsettled_after_onset"]:
        return 0.0
    return max(0.0, float(sums["settled_since"]) - onset)


def compute_metrics(scenario: Scenario, result: SimulationResult) -> dict:
    """The metrics of a recorded run: the accumulator over its steps."""
    rows = len(result.time)

    def series(values: ArrayLike, dtype: DTypeLike = float) -> np.ndarray:
        return np.ascontiguousarray(values, dtype=dtype).reshape(rows, 3)

    config = metric_config(scenario, float(result.time[-1]))
    sums = initial_sums()
    no_rows = np.zeros((0, 3))
    _accumulate_run(
        config[0],
        sums[0],
        np.ascontiguousarray(result.time, dtype=float),
        series(result.attitude),
        series(result.reference),
        series(result.commanded_torque),
        series(result.applied),
        series(result.breached, np.uint8),
        series(result.disturbance_estimate) if result.observer else no_rows,
        series(result.lumped_disturbance) if result.observer else no_rows,
        series(result.disturbance_torque) if result.observer else no_rows,
    )
    return metrics_from_sums(scenario, result.controller, result.observer, sums[0], scenario.scenario.step_s)


def failed_run_metrics(scenario: Scenario, controller: str, observer: bool, kind: str, message: str) -> dict:
    """The metrics of a run whose law failed (a :class:`~hil.core.controllers.base.LawFailure`):
    ``finite`` false, every error metric inf, and ``law_failure``: the failure's event kind
    (:mod:`hil.realtime.health`) and message. The run is that run's failure, not the study's."""
    sums = initial_sums()[0]
    sums["nonfinite"] = True
    metrics = metrics_from_sums(scenario, controller, observer, sums, scenario.scenario.step_s)
    metrics["duration_s"] = scenario.scenario.duration_s
    metrics["law_failure"] = {"kind": kind, "message": message}
    return metrics


def keeps_bound(metrics: dict) -> bool:
    """The run stays inside the prescribed bound ``F(t)`` (25)-(26) at every step, and finite."""
    return bool(metrics["finite"]) and metrics["time_outside_bound_s"] == 0.0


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
    outside = (error < lower[:, mask]) | (error > upper[:, mask])
    # asarray (the same array): to numpy's stubs any(axis=1) may be a scalar; of a 2-D array it is not
    return np.asarray(outside.any(axis=1))
