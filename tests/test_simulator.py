"""The in-process closed loop: determinism, the IV-B2 target, the delay model, metrics and the CLI."""

import json
import subprocess
import sys

import numpy as np
import pytest

from hil.config.scenario import load_scenario
from hil.sim.metrics import compute_metrics
from hil.sim.simulator import simulate
from hil.studies.paper import run_paper


def test_same_scenario_and_seed_give_identical_runs():
    scenario = load_scenario("iv_b2_fault_c").with_duration(1.5)
    first = simulate(scenario, "fpbsmc", True)
    second = simulate(scenario, "fpbsmc", True)
    for name in ("attitude", "commanded_torque", "disturbance_estimate", "disturbance_torque"):
        assert np.array_equal(getattr(first, name), getattr(second, name)), name
    other = simulate(scenario.with_seed(99), "fpbsmc", True)
    assert not np.array_equal(first.disturbance_torque, other.disturbance_torque)


def test_lumped_disturbance_is_the_spec_expression():
    """D = (eta - 1) tau + T'_e + tau_d with no delay (SPEC 3)."""
    scenario = load_scenario("iv_b2_fault_c").with_duration(2.0)
    r = simulate(scenario, "fpbsmc", True)
    expected = (r.efficiency - 1.0) * r.commanded_torque + r.bias + r.disturbance_torque
    assert np.allclose(r.lumped_disturbance, expected, rtol=1e-12, atol=1e-6)


@pytest.mark.parametrize("fault", ["a", "b", "c", "d"])
def test_fpbsmc_with_smdo_keeps_the_prescribed_bound_under_every_fault(fault):
    """The IV-B2 bound under faults (a)-(d), 3 s of each run (the full 10 s runs are in `hil paper`)."""
    scenario = load_scenario(f"iv_b2_fault_{fault}").with_duration(3.0)
    metrics = compute_metrics(scenario, simulate(scenario, "fpbsmc", True))
    assert metrics["time_outside_bound_s"] == 0.0
    assert metrics["finite"]


def test_fpbsmc_without_smdo_leaves_the_bound_under_fault_d():
    scenario = load_scenario("iv_b2_fault_d").with_duration(3.0)
    metrics = compute_metrics(scenario, simulate(scenario, "fpbsmc", False))
    assert metrics["time_outside_bound_s"] > 0.1
    assert metrics["breach_steps"] > 0 and metrics["finite"]


def test_paper_report_has_every_required_field(tmp_path):
    summary = run_paper(
        tmp_path, quick=True, jobs=1, names=("iv_a2_fault_model", "iv_b3_chirp"), log=lambda *_: None
    )
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["runs"] == json.loads(json.dumps(summary["runs"]))
    required = {
        "scenario",
        "controller",
        "smdo",
        "peak_error_rad",
        "rms_error_after_tf_rad",
        "final_error_rad",
        "time_outside_bound_s",
        "disturbance_estimate_rms_error",
    }
    for run in on_disk["runs"]:
        assert required <= run.keys()
    chirp = next(r for r in on_disk["runs"] if r["scenario"] == "iv_b3_chirp")
    assert chirp["smdo"] is True and chirp["disturbance_estimate_rms_error"] > 0
    claims = {c["id"]: c for c in on_disk["claims"]}
    assert {"id", "text", "reproduced", "numbers"} <= claims["IV-B3-inside"].keys()
    # Fig. 13: FPBSMC + SMDO keeps the chirp's error inside F(t) under fault (c), so the claim holds
    fpbsmc = next(r for r in on_disk["runs"] if r["scenario"] == "iv_b3_chirp" and r["controller"] == "fpbsmc"
                  and r["smdo"])  # fmt: skip
    assert fpbsmc["time_outside_bound_s"] == 0.0
    assert claims["IV-B3-inside"]["reproduced"] is True
    assert claims["IV-B1-faster"]["reproduced"] is None  # its runs were not part of this report
    assert (tmp_path / "iv_b3_chirp.png").stat().st_size > 10_000
    assert "IV-B3-inside" in (tmp_path / "report.md").read_text()


@pytest.mark.cli
def test_hil_sim_prints_metrics_as_json():
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "sim",
            "iv_b1_no_faults",
            "--controller",
            "fpbsmc",
            "--duration",
            "2",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    (metrics,) = json.loads(out.stdout)
    assert metrics["controller"] == "fpbsmc" and metrics["time_outside_bound_s"] == 0.0


def _metrics_by_numpy(scenario, result) -> dict:
    """The metrics computed independently, by whole-array numpy expressions (the accumulator of
    hil.sim.metrics must give the same numbers)."""
    from hil.sim.metrics import outside_bound

    mask = scenario.axes_mask.astype(bool)
    h, t = scenario.scenario.step_s, result.time
    error = result.error[:, mask]
    magnitude = np.abs(error).max(axis=1)
    outside = outside_bound(scenario, result)
    after_tf = t >= scenario.gains.fpbsmc.Tf
    window = t >= t[-1] - scenario.metrics.final_window_s
    band = scenario.metrics.settle_band_rad or scenario.gains.fpbsmc.P_Tf
    unsettled = np.nonzero(magnitude > band)[0]
    settling = 0.0 if unsettled.size == 0 else (None if unsettled[-1] == len(t) - 1 else t[unsettled[-1] + 1])
    faulty = [f for f in scenario.faults if f.efficiency < 1 or f.bias_amplitude_Nm or f.bias_offset_Nm]
    starts = [f.start_s for f in faulty]
    onset = min(starts, default=None)
    after_onset = t >= onset if onset is not None else np.zeros_like(t, dtype=bool)
    out = {
        "duration_s": t[-1] + h,
        "peak_error_rad": magnitude.max(),
        "fault_onset_s": onset,
        "peak_error_after_onset_rad": magnitude[after_onset].max() if after_onset.any() else None,
        "peak_error_after_tf_rad": magnitude[after_tf].max(),
        "rms_error_after_tf_rad": np.sqrt(np.mean(error[after_tf] ** 2)),
        "final_error_rad": magnitude[window].max(),
        "settling_time_s": settling,
        "time_outside_bound_s": outside.sum() * h,
        "time_outside_bound_after_tf_s": (outside & after_tf).sum() * h,
        "breach_steps": int(result.breached[:, mask].any(axis=1).sum()),
        "peak_torque_Nm": np.abs(result.commanded_torque[:, mask]).max(),
        "finite": bool(np.isfinite(result.commanded_torque).all() and np.isfinite(result.attitude).all()),
    }
    if result.observer:
        lumped, estimate = result.lumped_disturbance[:, mask], result.disturbance_estimate[:, mask]
        fault = lumped - result.disturbance_torque[:, mask]
        rms = np.sqrt(np.mean((estimate - lumped) ** 2))
        out["disturbance_estimate_rms_error"] = rms
        out["disturbance_estimate_relative_error"] = rms / np.sqrt(np.mean(lumped**2))
        out["fault_estimate_relative_error"] = np.sqrt(np.mean((estimate - fault) ** 2)) / np.sqrt(
            np.mean(fault**2)
        )
    return out


@pytest.mark.parametrize(
    ("name", "controller", "observer"),
    [("iv_b2_fault_c", "fpbsmc", True), ("iv_b2_fault_d", "bsmc", False), ("iv_a2_fault_model", "smc", False),
     ("demo_realtime", "fpbsmc", True)],
)  # fmt: skip
def test_metrics_accumulator_equals_whole_array_numpy(name, controller, observer):
    from hil.sim.metrics import METRIC_NAMES

    scenario = load_scenario(name).with_duration(2.5)
    result = simulate(scenario, controller, observer)
    metrics = compute_metrics(scenario, result)
    assert set(METRIC_NAMES) <= metrics.keys()
    expected = _metrics_by_numpy(scenario, result)
    if controller == "bsmc":  # the bound's test bites: BSMC leaves the bound under fault (d)
        assert expected["time_outside_bound_s"] > 0 and expected["breach_steps"] == 0
    for key, value in expected.items():
        if value is None or isinstance(value, bool | int):
            assert metrics[key] == value, key
        else:
            assert metrics[key] == pytest.approx(float(value), rel=1e-12, abs=1e-300), key
