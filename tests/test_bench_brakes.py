"""Brake actuation on the real-time bench (real processes, real UDP on 127.0.0.1, bounded in time).

- lockstep with ``--actuation brakes`` equals the in-process simulator under the same actuation bit
  for bit, on both plants: the plant reports the torque it applied in each STATE
  (``applied_torque``) and the controller's law and SMDO use it, as they do in process;
- the brake deflections are in every output (the in-process results, ``plant.npz``, the MCAP's
  ``/plant/timing``), and from those logs alone the travel and the rate stay within the chain's;
- the plant's actuation stage and step are compiled before READY (the first step is no compile);
- ``--actuation`` that needs a brake chain the parameter set lacks is one line, exit 2, before start.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from hil.bench.launcher import RunRefused, run_bench
from hil.bench.options import BenchOptions
from hil.bench.summary import print_summary
from hil.config.parameters import load_parameter_set
from hil.config.scenario import SCENARIO_DIR, load_scenario
from hil.io.protocol import INDEX, MessageType
from hil.io.telemetry import CLASSES, from_proto
from hil.sim.simulator import simulate

APPLIED = INDEX[MessageType.STATE]["applied_torque"]
BRAKES = INDEX[MessageType.TIMING]["brakes"]


def _no_fault_scenario(tmp_path: Path, plant: str) -> Path:
    """IV-B2's set-up (white noise, FPBSMC + SMDO) without faults or servos, on either plant, whose
    [actuator] stays ideal: the bench gets brakes from --actuation alone. Without faults and servo
    dynamics the bridge passes the command unchanged, so the bench's chain (bridge, then the plant's
    brakes) and the in-process chain (brakes, then the fault model) are the same blocks."""
    path = tmp_path / f"brakes_{plant}.toml"
    nine_dof = '\ncontrol_axes = "tracked"\n' if plant == "nine_dof" else "\n"
    path.write_text(
        f'extends = "{SCENARIO_DIR / "_iv_b2_base.toml"}"\n\n'
        f'[scenario]\nname = "brakes_{plant}"\ncontrollers = ["fpbsmc"]\nobserver = [true]{nine_dof}\n'
        f'[plant]\nmodel = "{plant}"\nparameter_set = "heavy"\n'
    )
    return path


@pytest.mark.parametrize(("plant", "duration"), [("second_order", 0.4), ("nine_dof", 0.4)])
@pytest.mark.bench
def test_lockstep_with_brakes_equals_the_in_process_simulator_bit_for_bit(tmp_path, plant, duration):
    path = _no_fault_scenario(tmp_path, plant)
    out = tmp_path / "run"
    summary = run_bench(
        BenchOptions(
            scenario=str(path),
            duration=duration,
            mode="lockstep",
            actuation="brakes",
            out=str(out),
            record=False,
        ),
        log=lambda *_: None,
    )
    scenario = load_scenario(path).with_duration(duration).with_actuation("brakes")
    reference = simulate(scenario, "fpbsmc", True)
    logged = np.load(out / "plant.npz")
    controller = np.load(out / "controller.npz")
    assert summary["steps"] == len(reference.time) and summary["missed_frames"] == 0
    # the brakes are really in the loop: they move, and the applied torque is not the command
    assert np.abs(reference.brakes[:, 2]).max() > 1e-3
    assert np.abs(reference.applied - reference.commanded_torque).max() > 1.0
    assert np.array_equal(logged["truth"][:, 0], reference.attitude)
    assert np.array_equal(logged["applied"], reference.applied)
    assert np.array_equal(logged["brakes"], reference.brakes)
    assert np.array_equal(controller["torque"], reference.commanded_torque)
    assert np.array_equal(controller["estimate"], reference.disturbance_estimate)
    # each STATE carries the torque applied over the step before it (zeros at step 0)
    assert np.array_equal(logged["truth"][1:, APPLIED], logged["applied"][:-1])
    assert not logged["truth"][0, APPLIED].any()


def test_the_in_process_results_carry_the_deflections_and_the_applied_torque():
    """In process, under brakes, the applied torque (what the law and the SMDO see) is not the
    command, and the results hold the deflections of every step, the third column right minus left."""
    scenario = load_scenario("demo_brakes").with_duration(0.3)
    brakes = simulate(scenario, "fpbsmc", True)
    assert np.abs(brakes.applied - brakes.commanded_torque).max() > 1.0
    assert brakes.brakes.shape == (len(brakes.time), 3)
    np.testing.assert_array_equal(brakes.brakes[:, 2], brakes.brakes[:, 1] - brakes.brakes[:, 0])


@pytest.mark.bench
def test_the_brakes_are_in_the_logs_within_the_chains_travel_and_rate(tmp_path):
    """demo_brakes in lockstep, recorded: plant.npz and the MCAP's /plant/timing give the
    deflections of every step; from them alone, travel and rate are within the winch's limits, and
    they agree with each other. The plant's kernels were compiled before it said READY."""
    out = tmp_path / "run"
    summary = run_bench(
        BenchOptions(scenario="demo_brakes", duration=0.5, mode="lockstep", out=str(out), rerun="off"),
        log=lambda *_: None,
    )
    chain = load_parameter_set("heavy").brakes
    step_s = load_scenario("demo_brakes").scenario.step_s
    brakes = np.load(out / "plant.npz")["brakes"]
    assert len(brakes) == summary["steps"] == 500
    timing = {}
    with open(out / "run.mcap", "rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=["/plant/timing"]):
            proto = CLASSES["Timing"]()
            proto.ParseFromString(message.data)
            timing[proto.step] = from_proto(MessageType.TIMING, proto)[BRAKES]
    assert sorted(timing) == list(range(summary["steps"]))  # lockstep: every step's telemetry
    recorded = np.array([timing[k] for k in range(summary["steps"])])
    assert np.array_equal(recorded, brakes)
    for series in (brakes, recorded):
        left_right = series[:, :2]
        rate = np.abs(np.diff(left_right, axis=0)) / step_s
        assert left_right.min() >= 0.0 and left_right.max() <= chain.max_deflection
        assert rate.max() <= chain.deflection_rate_per_s * (1 + 1e-9)
        assert rate.max() >= 0.5 * chain.deflection_rate_per_s  # the demo drives the winch to its limit
        np.testing.assert_array_equal(series[:, 2], series[:, 1] - series[:, 0])
    report = json.loads((out / "plant.json").read_text())
    assert report["actuation"]["kind"] == "brakes"
    assert report["actuation"]["brake_rate_max_per_s"] == pytest.approx(rate.max())
    compiled = report["compiled_at_ready"]
    assert set(compiled) == {"actuation_step", "brake_effectiveness", "report_into", "advance_checked"}
    assert min(compiled.values()) >= 1, compiled  # each kernel of the step had a signature at READY
    lines: list[str] = []  # the printed summary names the actuation and how often it saturated
    print_summary(summary, lines.append)
    said = [line for line in lines if line.strip().startswith("actuation: brakes")]
    assert (
        len(said) == 1 and f"saturated on {summary['actuation']['saturated_steps']} of 500 steps" in said[0]
    )


def _no_brakes_parameter_set(tmp_path: Path) -> Path:
    text = (Path(load_scenario("demo_brakes").source_path).parents[1] / "params" / "heavy.toml").read_text()
    head, _, tail = text.partition("[brakes]")
    rest = tail.split("\n[", 1)
    path = tmp_path / "no_brakes.toml"
    path.write_text(head + ("[" + rest[1] if len(rest) > 1 else ""))
    assert load_parameter_set(path).brakes is None
    return path


def test_brakes_without_a_chain_are_refused_before_anything_starts(tmp_path):
    params = _no_brakes_parameter_set(tmp_path)
    scenario = tmp_path / "no_chain.toml"
    scenario.write_text(
        f'extends = "{SCENARIO_DIR / "iv_b2_fault_c.toml"}"\n[scenario]\nname = "no_chain"\n'
        f'[plant]\nparameter_set = "{params}"\n'
    )
    with pytest.raises(RunRefused, match=r"^--actuation: 'brakes' needs a \[brakes\] chain"):
        run_bench(BenchOptions(scenario=str(scenario), actuation="brakes", out=str(tmp_path / "run")))
    assert not (tmp_path / "run" / "plant.json").exists()


@pytest.mark.cli
def test_hil_run_actuation_errors_are_one_line_exit_2(tmp_path):
    params = _no_brakes_parameter_set(tmp_path)
    scenario = tmp_path / "no_chain.toml"
    scenario.write_text(
        f'extends = "{SCENARIO_DIR / "iv_b2_fault_c.toml"}"\n[scenario]\nname = "no_chain"\n'
        f'[plant]\nparameter_set = "{params}"\n'
    )
    runs = {
        "no chain": ["--scenario", str(scenario), "--actuation", "limited"],
        "unknown": ["--actuation", "winch"],
    }
    for what, words in runs.items():
        proc = subprocess.run(
            [sys.executable, "-m", "hil.cli", "run", "--out", str(tmp_path / what), *words],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert proc.returncode == 2, (what, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1 and "--actuation" in proc.stderr, proc.stderr
        assert not (tmp_path / what / "plant.json").exists()


def test_hil_sim_takes_actuation_as_hil_run_does(capsys):
    """`hil sim --actuation brakes` runs the scenario under the brakes (the metrics say so and the
    applied torque stays within what the brakes make), as `hil run --actuation brakes` does."""
    from hil import cli

    argv = ["sim", "demo_realtime", "--actuation", "brakes", "--duration", "0.3", "--smdo", "on", "--json"]
    assert cli.main(argv) == 0
    (metrics,) = json.loads(capsys.readouterr().out)
    assert metrics["actuation"] == "brakes" and 0 < metrics["peak_applied_torque_Nm"] < 1e4
