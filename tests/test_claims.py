"""The claims' rules (hil.studies.claims): every mended rule can fail, a reset run counts as
breached, a diverged run is never finite, and the breach policy is shown."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.config.scenario import load_scenario
from hil.sim.batch import BatchCase, BatchSimulator
from hil.studies.claims import evaluate_claims
from hil.studies.paper import pbc_stability_bound, pbc_stable_step, with_policy

B2 = [f"iv_b2_fault_{f}" for f in "abcd"]


def _run(scenario: str, controller: str, smdo: bool, **metrics: float | None) -> dict:
    base = {
        "scenario": scenario,
        "controller": controller,
        "smdo": smdo,
        "settling_time_s": 0.1,
        "settling_after_onset_s": 0.1,
        "final_error_rad": 1e-4,
        "rms_error_after_onset_rad": 1e-4,
        "rms_error_after_tf_rad": 1e-4,
        "peak_error_after_onset_rad": 1e-3,
        "time_outside_bound_s": 0.0,
        "time_outside_bound_after_tf_s": 0.0,
        "fault_estimate_relative_error": 0.01,
        "disturbance_estimate_relative_error": 0.5,
    }
    return base | metrics


def _b2_runs(fpbsmc: dict, baseline: dict) -> list[dict]:
    """Every IV-B2 run, FPBSMC with ``fpbsmc``'s metrics and both baselines with ``baseline``'s."""
    runs = []
    for sc in B2:
        for smdo in (True, False):
            runs.append(_run(sc, "fpbsmc", smdo, **fpbsmc))
            runs += [_run(sc, c, smdo, **baseline) for c in ("bsmc", "pbc")]
    return runs


def _claim(runs: list[dict], cid: str, windows: dict | None = None) -> dict:
    return next(c for c in evaluate_claims(runs, windows) if c["id"] == cid)


def test_b2_faster_is_decided_after_the_fault_onset_and_can_fail():
    """FPBSMC settles first from t = 0 (the old rule holds) but last after the fault (the new rule
    fails); and the other way round."""
    runs = _b2_runs(
        {"settling_time_s": 0.05, "settling_after_onset_s": 0.9},
        {"settling_time_s": 0.5, "settling_after_onset_s": 0.2},
    )
    claim = _claim(runs, "IV-B2-faster")
    assert claim["reproduced"] is False
    assert claim["old"]["reproduced"] is True
    runs = _b2_runs(
        {"settling_time_s": 0.9, "settling_after_onset_s": 0.05},
        {"settling_time_s": 0.5, "settling_after_onset_s": 0.2},
    )
    claim = _claim(runs, "IV-B2-faster")
    assert claim["reproduced"] is True and claim["old"]["reproduced"] is False
    # never settled after the fault counts as slowest
    runs = _b2_runs({"settling_after_onset_s": None}, {"settling_after_onset_s": 3.0})
    assert _claim(runs, "IV-B2-faster")["reproduced"] is False


def test_b2_final_ranks_the_whole_window_after_the_fault_and_can_fail():
    """FPBSMC has the smallest last-second error (the old rule holds) after a large excursion that
    makes its RMS over the window after the fault the largest (the new rule fails)."""
    runs = _b2_runs(
        {"final_error_rad": 1e-6, "rms_error_after_onset_rad": 0.05},
        {"final_error_rad": 1e-4, "rms_error_after_onset_rad": 1e-3},
    )
    claim = _claim(runs, "IV-B2-final")
    assert claim["reproduced"] is False
    assert claim["old"]["reproduced"] is True
    assert "whole window after the fault" in claim["rule"]


def test_a1_closed_loop_is_labelled_a_controller_test_and_can_fail():
    """The closed-loop reading is a controller test, and it fails when the loops do not agree."""
    check = {"rms_difference_rad": 0.3, "consistent": False}
    windows = {"iv_a1_model_check": {"open_loop": dict(check), "closed_loop": dict(check)}}
    claim = _claim([], "IV-A1-closed-loop", windows)
    assert claim["kind"] == "controller test"
    assert "CONTROLLER TEST" in claim["rule"]
    assert claim["reproduced"] is False
    assert claim["rule_set_after_numbers"]
    windows["iv_a1_model_check"]["closed_loop"]["consistent"] = True
    assert _claim([], "IV-A1-closed-loop", windows)["reproduced"] is True


def test_b1_all_track_keeps_its_old_decision_and_can_fail():
    """A PBC that swings far past P0 after Tf and comes back: the old rule (the final error alone)
    holds, the new one fails; every rule set after its numbers keeps its old decision, in the
    claims (hence summary.json) and in the report's table of mended rules."""
    b1 = "iv_b1_no_faults"
    common = {
        "settle_band_rad": 2e-3,
        "P0_rad": 0.1,
        "final_error_rad": 1e-4,
        "peak_error_after_tf_rad": 1e-3,
    }
    runs = [_run(b1, c, False, **common) for c in ("fpbsmc", "bsmc")]
    runs.append(_run(b1, "pbc", False, **(common | {"peak_error_after_tf_rad": 4.8})))
    claim = _claim(runs, "IV-B1-all-track")
    assert claim["reproduced"] is False and claim["old"]["reproduced"] is True
    assert "F_Tf" in claim["old"]["rule"] and "P0" not in claim["old"]["rule"]
    runs[-1]["peak_error_after_tf_rad"] = 1e-3
    claim = _claim(runs, "IV-B1-all-track")
    assert claim["reproduced"] is True and claim["old"]["reproduced"] is True
    from hil.studies.claims import RULES_SET_AFTER_NUMBERS
    from hil.studies.paper import _claims_section

    claims = evaluate_claims(runs)
    assert {c["id"] for c in claims if c.get("old")} == set(RULES_SET_AFTER_NUMBERS)
    table = "\n".join(_claims_section({"claims": claims, "actuation": "ideal"}))
    for cid in RULES_SET_AFTER_NUMBERS:
        assert f"| {cid} | " in table.split("### Rules mended")[1], cid


def test_a_reset_run_is_reported_as_breached():
    """FPBSMC without the SMDO under fault (d): its funnel breaches and resets; the run counts as
    breached, with its resets and the time of the first, and its post-breach metrics are marked.
    With the SMDO it never breaches."""
    scenario = load_scenario("iv_b2_fault_d").with_duration(3.0)
    result = BatchSimulator([BatchCase(scenario, "fpbsmc", False), BatchCase(scenario, "fpbsmc", True)]).run()
    reset, clean = result.metrics
    assert reset["breach_policy"] == "reset"
    assert reset["breached"] is True
    assert reset["funnel_resets"] == reset["breach_steps"] > 0
    assert 0.3 <= reset["first_breach_s"] < 3.0  # after the bias starts
    assert "final_error_rad" in reset["after_first_breach"]
    assert reset["finite"] is True
    assert clean["breached"] is False and clean["funnel_resets"] == 0 and clean["first_breach_s"] is None
    assert clean["after_first_breach"] == []


def test_a_diverged_run_is_never_finite():
    """PBC at 1 ms in IV-B1 with the clamp policy: its error runs away (under reset a restart of the
    funnel hides it); the run is not finite and says when it diverged."""
    scenario = with_policy(load_scenario("iv_b1_no_faults"), "clamp").with_duration(6.0)
    metrics = BatchSimulator([BatchCase(scenario, "pbc", False)]).run().metrics[0]
    assert metrics["breach_policy"] == "clamp"
    assert metrics["funnel_resets"] == 0
    assert metrics["diverged_at_s"] is not None and 1.0 < metrics["diverged_at_s"] < 6.0
    assert metrics["finite"] is False
    assert metrics["peak_error_rad"] > 2 * math.pi


def _pbc_at(name: str, ratio: float, duration_s: float = 5.0, offset_rad: float = 1e-4):
    """PBC alone on ``name`` at ``ratio`` times its stability bound, its funnel at ``rho_inf`` from
    the start (the bound's premise), ``clamp`` policy, starting ``offset_rad`` off the reference."""
    from dataclasses import replace

    base = load_scenario(name)
    g = replace(base.gains.pbc, rho0=base.gains.pbc.rho_inf, breach_policy="clamp")
    # the IV-B1 sinusoid's start (0.2 sin(t - 0.15)), the attitude off by offset, the rate matched
    attitude, rate = [0.0, 0.0, 0.2 * math.sin(-0.15) + offset_rad], [0.0, 0.0, 0.2 * math.cos(-0.15)]
    scenario = replace(
        base,
        gains=replace(base.gains, pbc=g),
        plant=replace(base.plant, initial_attitude_rad=attitude, initial_rate_rad_s=rate),
        reference=replace(load_scenario("iv_b1_no_faults").reference),
        faults=[],
        disturbance=load_scenario("iv_b1_no_faults").disturbance,
    )
    step = ratio * pbc_stability_bound(scenario)
    scenario = replace(scenario, scenario=replace(scenario.scenario, step_s=step, duration_s=duration_s))
    return scenario, BatchSimulator([BatchCase(scenario, "pbc", False)], record=True).run()


@pytest.mark.parametrize("name", ["iv_b1_no_faults", "iv_b2_fault_c"])
def test_pbc_stability_bound_is_where_the_sampled_loop_turns_unstable(name):
    """``h < 2 (k4 + k5) / (kappa'^2 + k4 k5)``: 4.0e-5 s with Table I, 2.5e-4 s with Table II. At 0.9
    of it the error decays, at 1.1 it grows until it breaches the funnel, both at the rate
    ``(k4 + k5)(h/h_max - 1)/2`` per second of the linearised map; the old reading
    ``(k4 + k5) rho_inf^2 / 4`` lies a factor 2 below."""
    scenario = load_scenario(name)
    g = scenario.gains.pbc
    bound = pbc_stability_bound(scenario)
    assert bound == pytest.approx(2 * (g.k4 + g.k5) / ((2 / g.rho_inf) ** 2 + g.k4 * g.k5))
    assert bound == pytest.approx({"iv_b1_no_faults": 4.0e-5, "iv_b2_fault_c": 2.5e-4}[name], rel=1e-3)
    assert bound == pytest.approx(2 * (g.k4 + g.k5) * g.rho_inf**2 / 4, rel=0.01)  # twice the old figure
    assert pbc_stable_step(scenario) < bound
    rate = (g.k4 + g.k5) * 0.1 / 2  # per second, at 0.9 and 1.1 of the bound
    for ratio, sign in ((0.9, -1), (1.1, 1)):
        sc, result = _pbc_at(name, ratio)
        error = np.abs(result.member(0).error[:, 2])
        t = np.arange(len(error)) * sc.scenario.step_s
        metrics = result.metrics[0]
        if sign < 0:
            assert metrics["breach_steps"] == 0 and metrics["finite"]
            window = t < 4.5
        else:
            assert metrics["breach_steps"] > 0, f"{ratio} of the bound: never breached"
            near = t[error > 0.15 * g.rho_inf][0]  # the error nears the funnel: the linearisation ends
            window = t < near
        # the envelope's log-slope (the peaks of |e| over 0.25 s windows) against the predicted rate
        edges = np.arange(t[window][0], t[window][-1], 0.25)
        peaks = [error[window & (t >= e0) & (t < e0 + 0.25)].max() for e0 in edges[:-1]]
        slope = np.polyfit(edges[:-1], np.log(peaks), 1)[0]
        # decay as predicted (measured -1.00 /s); growth a little faster (1.10 and 1.06 /s: kappa' grows
        # with |e'|, the loop's nonlinearity)
        assert slope == pytest.approx(sign * rate, rel=0.05 if sign < 0 else 0.15), (ratio, slope)


def test_each_variant_decides_iv_a1_under_its_own_actuation():
    """The claims under each actuation take IV-A1 from a model check under that actuation: the
    'PBC at its stable step' column (ideal torque) agrees with the ideal model check, not with the
    brakes' one, whichever actuation the main runs used."""
    from hil.studies.paper import claim_variants

    variants = claim_variants(["iv_a1_model_check"], True, ["brakes"], jobs=2)

    def closed(label: str) -> dict:
        claim = next(c for c in variants[label]["claims"] if c["id"] == "IV-A1-closed-loop")
        return claim["numbers"][0]

    ideal, brakes = closed("ideal/PBC at its stable step"), closed("brakes/reset")
    # FPBSMC + SMDO tracks on both plants under ideal torque (1.2e-5 rad RMS apart); under the
    # brakes the two loops part (0.42 rad RMS over the full run)
    assert ideal["consistent"] is True and ideal["rms_difference_rad"] < 1e-3
    assert brakes["consistent"] is False and brakes["rms_difference_rad"] > 100 * ideal["rms_difference_rad"]


def test_claim_map_decides_every_claim_at_every_point(tmp_path):
    """A torque limit far above every command decides every claim as the unlimited runs do; the
    brakes' own limit (1e4 N m) turns FPBSMC's IV-B1 bound claim; the report, JSON and a figure per
    claim are written."""
    from hil.studies.claim_map import Axis, ClaimMapInfo, ClaimMapSpec, mapped_scenarios, run_claim_map
    from hil.studies.paper import batch_runs

    spec = ClaimMapSpec(
        ClaimMapInfo("t", "test", quick=True),
        [Axis("torque_limit_Nm", [1e4, 1e9]), Axis("slew_time_s", [0.001])],
    )
    result = run_claim_map(spec, tmp_path, log=lambda *_: None)
    low, high = (p["claims"] for p in result["points"])
    runs, windows = batch_runs(mapped_scenarios(True))
    ideal = {c["id"]: c["reproduced"] for c in evaluate_claims(runs, windows) if c["reproduced"] is not None}
    assert high == ideal
    assert ideal["IV-B1-inside"] is True and low["IV-B1-inside"] is False
    assert result["runs"] == 2 * len(runs)
    assert (tmp_path / "IV-B1-inside.png").stat().st_size > 5_000
    assert "IV-B1-inside" in (tmp_path / "report.md").read_text()
