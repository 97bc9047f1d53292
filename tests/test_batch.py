"""The batch simulator: every member equals the scalar in-process simulator of its case."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from hil.config.scenario import load_scenario
from hil.core.bldc import ServoConfig
from hil.core.faults import FaultSegment
from hil.sim.batch import BatchCase, BatchError, BatchSimulator, simulate_case
from hil.sim.metrics import compute_metrics

TOLERANCE = 1e-9


def _assert_member_equals_scalar(result, i: int) -> None:
    case = result.cases[i]
    scalar = simulate_case(case)
    member = result.member(i)
    torque_scale = max(1.0, float(np.abs(scalar.commanded_torque).max()))
    for name in ("attitude", "rate", "reference", "reference_rate", "efficiency", "bias"):
        assert np.abs(getattr(member, name) - getattr(scalar, name)).max() <= TOLERANCE, name
    for name in ("commanded_torque", "delivered_torque", "disturbance_torque", "disturbance_estimate"):
        diff = np.abs(getattr(member, name) - getattr(scalar, name)).max()
        assert diff <= TOLERANCE * torque_scale, (name, diff)
    assert np.array_equal(member.breached, scalar.breached)
    assert np.allclose(member.law_bound, scalar.law_bound, rtol=TOLERANCE, atol=0, equal_nan=True)
    # the metrics accumulated while stepping equal hil.sim.metrics on the scalar run
    expected = compute_metrics(case.scenario, scalar)
    got = result.metrics[i]
    assert got.keys() == expected.keys()
    for key, value in expected.items():
        if isinstance(value, float) and got[key] is not None:
            assert math.isclose(got[key], value, rel_tol=TOLERANCE, abs_tol=1e-12), (key, got[key], value)
        else:
            assert got[key] == value, (key, got[key], value)


def test_second_order_members_equal_scalar_runs():
    """All four laws, SMDO on and off, faults (a)-(d), TD step, sinusoid and chirp references,
    a pipeline delay, netem delay with jitter on the command link, an inertia mismatch."""
    cases = []
    for name in ("iv_a2_fault_model", "iv_b2_fault_a", "iv_b2_fault_b", "iv_b2_fault_d", "iv_b3_chirp"):
        sc = load_scenario(name).with_duration(1.6)
        for controller in ("fpbsmc", "smc", "bsmc", "pbc"):
            cases.append(BatchCase(sc, controller, controller != "smc"))
    c = load_scenario("iv_b2_fault_c").with_duration(1.6)
    cases += [
        BatchCase(c, "fpbsmc", False),
        BatchCase(c.with_seed(7), "fpbsmc", True, delay_ms=3.0, jitter_ms=1.5),
        BatchCase(c, "bsmc", True, delay_ms=2.0),
        BatchCase(replace(c, plant=replace(c.plant, controller_inertia_scale=0.7)), "fpbsmc", True),
        BatchCase(replace(c, scenario=replace(c.scenario, actuation_delay_steps=2)), "pbc", True),
    ]
    assert any(case.scenario.disturbance.std_Nm > 0 for case in cases)  # the noise path is covered
    result = BatchSimulator(cases, record=True).run(chunk_steps=333)  # chunks that split the run
    for i in range(len(cases)):
        _assert_member_equals_scalar(result, i)
    # members differ from one another: the batch does not broadcast one run
    assert len({round(m["rms_error_after_tf_rad"], 12) for m in result.metrics}) > len(cases) // 2


def test_any_netem_command_link_equals_the_scalar_link():
    """Loss (random, correlated, Gilbert-Elliott), duplicates, corruption (dropped as by the CRC),
    reordering, a rate, a small queue limit, and delay distributions with correlation, each member
    equal to the scalar run with :class:`hil.sim.link.DelayedLink`; one Pareto tail outgrows the
    command ring, which is then regrown between chunks."""
    c = load_scenario("iv_b2_fault_c").with_duration(1.2)
    links = [
        (0.0, 0.0, "loss 20%"),
        (3.0, 1.0, "loss 10% 50%"),
        (0.0, 0.0, "loss gemodel 5% 30% 80% 1%"),
        (2.0, 0.0, "duplicate 30% corrupt 10%"),
        (0.0, 0.0, "delay 4ms 3ms 25% distribution normal reorder 20% 30% gap 3"),
        (0.0, 0.0, "delay 2ms 40ms distribution pareto"),
        (1.0, 0.0, "rate 1mbit limit 4"),  # 1.3 Mbit/s of commands: the queue fills
    ]
    cases = [
        BatchCase(
            c.with_seed(3 + i), ("fpbsmc", "bsmc", "smc")[i % 3], True, d, j, link_seed=11 + i, netem=text
        )
        for i, (d, j, text) in enumerate(links)
    ]
    cases.append(BatchCase(c, "fpbsmc", True, delay_ms=2.0, jitter_ms=1.0))  # the vectorised path beside
    simulator = BatchSimulator(cases, record=True)
    ring = simulator.link_cmd.shape[1]
    result = simulator.run(chunk_steps=300)
    assert simulator.link_cmd.shape[1] > ring  # the Pareto delays outgrew the first ring
    for i in range(len(cases)):
        _assert_member_equals_scalar(result, i)
    lossy = result.member(0)  # before the bias (0.3 s), a lost command shows as a held torque
    early = slice(1, 300)
    held = np.all(lossy.delivered_torque[early] == lossy.delivered_torque[0:299], axis=1)
    assert 0.1 < held.mean() < 0.3, held.mean()


def test_a_case_refuses_a_netem_it_cannot_run():
    from hil.core.netem import NetemError

    c = load_scenario("iv_b2_fault_c")
    with pytest.raises(NetemError, match="delay of its own"):
        BatchCase(c, "fpbsmc", True, delay_ms=2.0, netem="delay 3ms")
    with pytest.raises(NetemError, match="steps"):
        BatchCase(c, "fpbsmc", True, netem="steps 3")
    with pytest.raises(NetemError, match="lose"):
        BatchCase(c, "fpbsmc", True, netem="lose 3%")


def test_nine_dof_members_equal_scalar_runs():
    sc = replace(load_scenario("demo_realtime").with_duration(0.6), servo=None)
    faults = [FaultSegment(0.2, efficiency=0.6, bias_amplitude_Nm=4e4, bias_frequency_rad_s=3.0)]
    cases = [
        BatchCase(sc, "fpbsmc", True),
        BatchCase(sc, "bsmc", False),
        BatchCase(replace(sc, faults=faults), "smc", True),
        BatchCase(replace(sc, faults=faults), "pbc", True, delay_ms=2.0, jitter_ms=1.0),
        BatchCase(replace(sc, plant=replace(sc.plant, controller_inertia_scale=1.3)), "fpbsmc", True),
    ]
    result = BatchSimulator(cases, record=True).run(chunk_steps=250)
    for i in range(len(cases)):
        _assert_member_equals_scalar(result, i)


def test_members_with_servos_equal_scalar_runs():
    """The BLDC servo emulator in the loop: the demo (9-DOF), physical faults, ideal servos."""
    demo = load_scenario("demo_realtime").with_duration(0.5)
    c = load_scenario("iv_b2_fault_c").with_duration(1.6)
    hot = ServoConfig(fault_source="physical", winding_temperature_C=120.0, field_torque_Nm=0.01)
    nine_dof = [BatchCase(demo, "fpbsmc", True), BatchCase(demo, "bsmc", True, delay_ms=2.0)]
    second_order = [
        BatchCase(replace(c, servo=hot, faults=[]), "fpbsmc", True),
        BatchCase(replace(c, servo=ServoConfig(dynamics="ideal")), "smc", False),
        BatchCase(replace(c, servo=ServoConfig(bandwidth_hz=20.0)), "pbc", True),
    ]
    for cases in (nine_dof, second_order):
        result = BatchSimulator(cases, record=True).run(chunk_steps=300)
        for i in range(len(cases)):
            _assert_member_equals_scalar(result, i)


def test_a_batch_refuses_what_it_cannot_run():
    b2 = load_scenario("iv_b2_fault_c").with_duration(0.1)
    demo = load_scenario("demo_realtime").with_duration(0.1)
    with pytest.raises(BatchError, match="share step, duration and plant"):
        BatchSimulator([BatchCase(b2, "fpbsmc", True), BatchCase(demo, "fpbsmc", True)])
    with pytest.raises(BatchError, match="at least one"):
        BatchSimulator([])


def test_metrics_without_traces_match_recorded_run():
    sc = load_scenario("iv_b2_fault_d").with_duration(1.0)
    cases = [BatchCase(sc.with_seed(s), "fpbsmc", True) for s in (1, 2, 3)]
    lean = BatchSimulator(cases).run()
    full = BatchSimulator(cases, record=True).run()
    assert lean.traces is None and lean.metrics == full.metrics
    with pytest.raises(ValueError, match="record=True"):
        lean.member(0)


def test_latency_study_batch_equals_its_scalar_cases(tmp_path):
    """`hil latency-study` runs as one batch; each row equals the scalar run_case with DelayedLink."""
    from hil.studies.latency import run_case, study

    summary = study(
        "iv_b2_fault_c", tmp_path, delays=(0.0, 4.0), jitter_fraction=0.5, controllers=("fpbsmc", "bsmc"),
        duration=2.0, seed=3, log=lambda *_: None,
    )  # fmt: skip
    assert len(summary["rows"]) == 2 * 3
    for row in summary["rows"]:
        expected = run_case(
            "iv_b2_fault_c", row["controller"], row["delay_ms"], row["jitter_ms"], 2.0, seed=3
        )
        assert row.keys() == expected.keys()
        for key, value in expected.items():
            assert row[key] == (pytest.approx(value, rel=1e-12) if isinstance(value, float) else value), key
    assert (tmp_path / "report.md").exists() and (tmp_path / "latency.png").exists()


@pytest.mark.cli
def test_latency_study_with_extra_netem_options(tmp_path):
    """`hil latency-study --netem 'loss 10%'`: every case's link also loses; rows equal run_case;
    a delay of its own, or a bad word, is refused before anything runs (exit 2)."""
    import subprocess
    import sys

    from hil.studies.latency import run_case, study

    summary = study(
        "iv_b2_fault_c", tmp_path, delays=(0.0, 3.0), jitter_fraction=0.0, controllers=("fpbsmc",),
        duration=2.5, seed=2, log=lambda *_: None, netem="loss 10%",
    )  # fmt: skip
    assert [r["netem"] for r in summary["rows"]] == ["loss 10%", "delay 3.0ms loss 10%"]
    for row in summary["rows"]:
        expected = run_case("iv_b2_fault_c", "fpbsmc", row["delay_ms"], 0.0, 2.5, seed=2, netem="loss 10%")
        assert row["rms_error_after_tf_rad"] == pytest.approx(expected["rms_error_after_tf_rad"], rel=1e-12)
    plain = run_case("iv_b2_fault_c", "fpbsmc", 3.0, 0.0, 2.5, seed=2)
    assert plain["rms_error_after_tf_rad"] != summary["rows"][1]["rms_error_after_tf_rad"]  # it lost some
    assert "Every link also has `loss 10%`." in (tmp_path / "report.md").read_text()
    for bad, reason in (("delay 3ms", "delay of its own"), ("lose 3%", "lose")):
        cli = subprocess.run(
            [sys.executable, "-m", "hil.cli", "latency-study", "--netem", bad, "--out", str(tmp_path / "x")],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert cli.returncode == 2 and "--netem" in cli.stderr and reason in cli.stderr, cli.stderr
        assert not (tmp_path / "x").exists()
