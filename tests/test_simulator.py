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
