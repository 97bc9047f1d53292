"""A user's control law runs everywhere the paper's laws run (docs/controllers.md).

- the example law (examples/pid_feedforward) loads by module path, by entry point and from a
  scenario's [controller] table with its parameters, and `hil sim` runs it;
- `hil run --mode lockstep` with it equals `hil sim` to 1e-9 (real processes, real UDP);
- the batch falls back to the scalar simulator for it, says so, and equals the scalar runs; a
  campaign sweeps it beside a paper's law; `hil latency-study` takes it;
- `hil compare` decides the paper's claims for a law in FPBSMC's place: the paper's own FPBSMC
  through the plug-in path gets FPBSMC's verdicts and metrics;
- a law that raises, returns NaN or is too slow for 1 kHz: a clear event, its verdict, and a
  controller client that keeps stepping; in `hil sim`, a one-line message and exit 3;
- a bad --controller or [controller] table: one line, exit 2, before anything runs.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil import cli
from hil.config.controllers import ENTRY_POINT_GROUP, registered_controllers, resolve_controller
from hil.config.loading import ConfigError
from hil.config.scenario import build_control, load_scenario
from hil.core.controllers.base import LawFailure
from hil.core.plants.base import Measurement
from hil.realtime.health import EXIT_LOOP_FAILED, EXIT_USAGE, FAILED_VERDICT, verdict
from hil.sim.batch import BatchCase, BatchSimulator, simulate_case
from hil.sim.metrics import compute_metrics
from hil.sim.simulator import simulate

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "pid_feedforward"
LAW = "pid_feedforward.law:PidFeedForward"
LAWS = Path(__file__).with_name("user_laws.py")


def user_law(name: str) -> str:
    return f"{LAWS}:{name}"


@pytest.fixture
def example(monkeypatch, tmp_path):
    """The example importable here and in the processes a test starts, and registered as
    ``pid_ff`` by a dist-info on the path (what `pip install examples/pid_feedforward` makes)."""
    dist = tmp_path / "site" / "parafoil_hil_pid_feedforward-0.1.0.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text(
        "Metadata-Version: 2.1\nName: parafoil-hil-pid-feedforward\nVersion: 0.1.0\n"
    )
    (dist / "entry_points.txt").write_text(f"[{ENTRY_POINT_GROUP}]\npid_ff = {LAW}\n")
    paths = [str(EXAMPLE), str(dist.parent)]
    for path in paths:
        monkeypatch.syspath_prepend(path)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([*paths, os.environ.get("PYTHONPATH", str(ROOT))]))
    return tmp_path


def _scenario_file(tmp_path: Path, controller_table: str, name: str = "user.toml") -> Path:
    path = tmp_path / name
    base = ROOT / "hil" / "scenarios" / "iv_b2_fault_c.toml"
    path.write_text(f'extends = "{base}"\n\n{controller_table}')
    return path


def _sim(capsys, *argv) -> tuple[int, str, str]:
    code = cli.main(["sim", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_the_example_loads_by_module_path_by_entry_point_and_from_a_controller_table(example, capsys):
    assert registered_controllers()["pid_ff"] == LAW
    runs = {}
    for name in (LAW, "pid_ff"):
        code, out, err = _sim(
            capsys, "iv_b2_fault_c", "--controller", name, "--smdo", "on", "--duration", "1", "--json"
        )
        assert code == 0, err
        runs[name] = json.loads(out)[0]
    assert runs[LAW]["controller"] == LAW and runs["pid_ff"]["controller"] == "pid_ff"
    keys = ("rms_error_after_tf_rad", "peak_error_after_onset_rad", "final_error_rad")
    assert [runs[LAW][k] for k in keys] == [runs["pid_ff"][k] for k in keys]  # the same law
    fpbsmc = compute_metrics(*_with(load_scenario("iv_b2_fault_c").with_duration(1.0), "fpbsmc"))
    assert runs[LAW]["peak_error_after_onset_rad"] != fpbsmc["peak_error_after_onset_rad"]  # not FPBSMC
    # a [controller] table: its name in `controllers`, its parameters reach the law
    slow = _scenario_file(
        example,
        '[scenario]\ncontrollers = ["pid"]\nobserver = [true]\nduration_s = 1.0\n\n'
        f'[controller]\nname = "pid"\nlaw = "{LAW}"\n'
        "[controller.parameters]\nnatural_frequency_rad_s = 3.0\n",
    )
    code, out, err = _sim(capsys, str(slow), "--json")
    assert code == 0, err
    tuned = json.loads(out)[0]
    assert tuned["controller"] == "pid"
    assert tuned["peak_error_after_onset_rad"] > 1.2 * runs[LAW]["peak_error_after_onset_rad"]  # softer gains


def _with(scenario, controller, observer=True):
    return scenario, simulate(scenario, controller, observer)


@pytest.mark.bench
def test_lockstep_with_the_users_law_equals_hil_sim(example):
    from hil.bench.launcher import run_bench
    from hil.bench.options import BenchOptions

    out = example / "run"
    summary = run_bench(
        BenchOptions(
            scenario="iv_b2_fault_c",
            duration=0.5,
            mode="lockstep",
            out=str(out),
            controller="pid_ff",
            record=False,
        )
    )
    reference = simulate(load_scenario("iv_b2_fault_c").with_duration(0.5), "pid_ff", True)
    plant = np.load(out / "plant.npz")
    assert summary["controller"] == "pid_ff" and summary["steps"] == len(reference.time)
    assert np.abs(plant["truth"][:, 0] - reference.attitude).max() <= 1e-9
    assert np.abs(plant["applied"] - reference.delivered_torque).max() <= 1e-9
    logged = np.load(out / "controller.npz")  # the law's diagnostics are in the controller's log
    assert logged["diagnostic_integral"].shape == (500, 3) and logged["diagnostic_integral_step"][-1] == 499
    law = json.loads((out / "controller.json").read_text())["law"]
    assert law["controller"] == "pid_ff" and law["cpu_us"]["p50"] > 0 and law["wall_us"]["p99"] > 0
    assert law["errors"] == law["nonfinite"] == 0  # (overruns: CPU time, which a loaded host can inflate)
    assert not [e for e in summary["events"] if e["kind"] in ("law_error", "command_nonfinite")]


def test_the_batch_runs_a_users_law_in_the_scalar_simulator_and_equals_it(example):
    sc = load_scenario("iv_b2_fault_c").with_duration(0.8)
    cases = [
        BatchCase(sc, "fpbsmc", True),
        BatchCase(sc, LAW, True, delay_ms=2.0),
        BatchCase(sc, "pbc", False),
        BatchCase(sc, LAW, False),
    ]
    lines: list[str] = []
    result = BatchSimulator(cases, record=True, log=lines.append).run()
    assert len(lines) == 1 and LAW in lines[0] and "scalar simulator" in lines[0] and "steps/s" in lines[0]
    assert result.fallback["runs"] == 2 and result.fallback["steps_per_s"] > 0
    for i, case in enumerate(cases):
        scalar = simulate_case(case)
        assert result.metrics[i] == compute_metrics(sc, scalar)
        assert np.abs(result.member(i).attitude - scalar.attitude).max() <= 1e-9
    assert result.metrics[1] != result.metrics[3]  # the link and the SMDO reached the user's law
    assert BatchSimulator(cases[:1] + cases[2:3]).run().fallback is None  # paper's laws: compiled


@pytest.mark.dask
def test_a_campaign_sweeps_a_users_law_beside_a_papers(example):
    from hil.studies.campaign import expand, load_spec, read_table, run_campaign

    spec_file = example / "byoc.toml"
    spec_file.write_text(
        '[campaign]\nname = "byoc"\n\n[[sweep]]\nname = "laws"\nscenario = ["iv_b2_fault_c"]\n'
        f'controller = ["fpbsmc", "pid_ff", "{LAW}"]\nobserver = [true]\nseed = [2]\nduration_s = 1.8\n'
    )
    spec = load_spec(spec_file)
    runs = expand(spec)
    manifest = run_campaign(spec, example / "out", workers=1, progress=False, log=lambda *_: None)
    assert manifest["complete"]
    rows = read_table(example / "out" / "results.csv")
    assert [r["controller"] for r in rows] == ["fpbsmc", "pid_ff", LAW]
    for row, run in zip(rows, runs, strict=True):
        expected = compute_metrics(run.case.scenario, simulate_case(run.case))
        assert row["rms_error_after_tf_rad"] == pytest.approx(expected["rms_error_after_tf_rad"], rel=1e-12)
    assert (
        rows[1]["rms_error_after_tf_rad"]
        == rows[2]["rms_error_after_tf_rad"]
        != rows[0]["rms_error_after_tf_rad"]
    )
    assert "pid_ff" in (example / "out" / "report.md").read_text()


def test_the_latency_study_takes_a_users_law(example):
    from hil.studies.latency import study

    lines: list[str] = []
    summary = study(
        "iv_b2_fault_c", example / "lat", (0.0, 5.0), 0.0, ("fpbsmc", "pid_ff"), 1.0, log=lines.append
    )
    assert [r["controller"] for r in summary["rows"]] == ["fpbsmc", "fpbsmc", "pid_ff", "pid_ff"]
    assert summary["scalar_fallback"]["runs"] == 2 and any("scalar simulator" in x for x in lines)
    assert "scalar simulator" in (example / "lat" / "report.md").read_text()


def test_compare_decides_the_claims_for_a_law_in_fpbsmcs_place(tmp_path):
    """The paper's FPBSMC through the plug-in path (its Python law) gets the built-in's verdicts."""
    from hil.studies.compare import compare

    law = user_law("PaperFpbsmc")
    started = time.perf_counter()
    summary = compare(
        law, "fpbsmc", tmp_path, jobs=1, log=lambda *_: None, scenarios=("iv_b1_no_faults",), duration=2.5
    )
    assert time.perf_counter() - started < 120
    mine, theirs = summary["claims"][law], summary["claims"]["fpbsmc"]
    assert [c["id"] for c in mine] == [c["id"] for c in theirs]
    decided = [c for c in mine if c["reproduced"] is not None]
    assert {c["id"] for c in decided} == {"IV-B1-all-track", "IV-B1-faster", "IV-B1-inside", "IV-B1-final"}
    assert [c["reproduced"] for c in mine] == [c["reproduced"] for c in theirs]
    runs = {(r["controller"], r["smdo"]): r for r in summary["runs"]}
    for smdo in (True, False):
        a, b = runs[("fpbsmc", smdo)], runs[(law, smdo)]
        assert b["rms_error_after_tf_rad"] == pytest.approx(a["rms_error_after_tf_rad"], rel=1e-6, abs=1e-12)
    report = (tmp_path / "compare.md").read_text()
    assert "## Claims" in report and "## Head to head" in report and f"`{law}`" in report
    assert (tmp_path / "iv_b1_no_faults.png").stat().st_size > 10_000


def test_compare_of_the_example_differs_from_fpbsmc(example):
    from hil.studies.compare import compare

    summary = compare("pid_ff", "fpbsmc", example / "cmp", jobs=1, log=lambda *_: None,
                      scenarios=("iv_b2_fault_c",), duration=2.0)  # fmt: skip
    runs = {(r["controller"], r["smdo"]): r for r in summary["runs"]}
    assert set(runs) >= {
        ("pid_ff", True),
        ("pid_ff", False),
        ("fpbsmc", True),
        ("bsmc", True),
        ("pbc", False),
    }
    # the SMDO compensates the user's law as it does the paper's: fault (c) is followed far better with it
    assert (
        runs[("pid_ff", True)]["rms_error_after_tf_rad"]
        < 0.2 * runs[("pid_ff", False)]["rms_error_after_tf_rad"]
    )
    peak = [c for c in summary["claims"]["pid_ff"] if c["id"] == "IV-B2-peak"][0]
    assert peak["reproduced"] is None  # it needs faults (a)-(d): not decided from (c) alone
    report = (example / "cmp" / "compare.md").read_text()
    assert "| iv_b2_fault_c | yes | `fpbsmc` |" in report and "| | | `pid_ff` |" in report


# --- a law that fails -----------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "kind"), [("RaisingLaw", "law_error"), ("NanLaw", "command_nonfinite")])
def test_hil_sim_stops_a_failing_law_with_one_line_and_exit_3(capsys, name, kind):
    code, out, err = _sim(capsys, "iv_b2_fault_c", "--controller", user_law(name), "--duration", "0.2")
    assert code == EXIT_LOOP_FAILED
    assert len(err.strip().splitlines()) == 1 and kind in err and "t = 0.05 s (step 50)" in err, err
    with pytest.raises(LawFailure) as failure:
        simulate(load_scenario("iv_b2_fault_c").with_duration(0.2), user_law(name), True)
    assert failure.value.kind == kind


class _Node:
    def __init__(self) -> None:
        self.events: list[dict] = []

    def event(self, kind, sim_time_s, **detail) -> None:
        self.events.append({"kind": kind, "sim_time_s": sim_time_s, **detail})


def test_the_law_watch_counts_every_failure_and_records_one_event_a_second():
    from controller_client.client import LawWatch

    scenario = load_scenario("iv_b2_fault_c")
    stack = build_control(scenario, user_law("NanLaw"), True)
    node = _Node()
    watch = LawWatch(node, "nan", budget_ns=-1)  # every step is over a budget below zero
    zero = Measurement(np.zeros(3), np.zeros(3))
    from hil.config.scenario import build_reference

    reference = build_reference(scenario)
    for k in range(2500):
        t = k * 1e-3
        out = watch.step(stack, t, zero, reference.sample(t), 1e-3)
        assert np.isfinite(out.torque).all()
        if t >= 0.05:
            assert (out.torque == 0).all()  # the failing step gets zero torque
    report = watch.report()
    assert report["nonfinite"] == 2450 and report["overruns"] == 2500
    assert [e["sim_time_s"] for e in node.events if e["kind"] == "command_nonfinite"] == pytest.approx(
        [0.05, 1.05, 2.05]
    )
    assert [e["sim_time_s"] for e in node.events if e["kind"] == "law_overrun"] == pytest.approx(
        [0.0, 1.0, 2.0]
    )
    assert verdict(node.events)[0] == FAILED_VERDICT


@pytest.mark.parametrize(
    ("name", "said"),
    [
        ("ExitingLaw", "SystemExit: the user's law called exit()"),
        ("InterruptingLaw", "KeyboardInterrupt"),
        ("WrongBoundLaw", "returned a bound of shape (2,), not (3,)"),
    ],
)
def test_a_law_that_exits_interrupts_or_returns_a_bad_bound_is_a_law_error(name, said):
    """Not an Exception (SystemExit, KeyboardInterrupt), or a bound the COMMAND cannot carry:
    the step's failure (``law_error``, zero torque), and the watch goes on; a SIGINT of the
    process itself still ends it."""
    from controller_client.client import LawWatch
    from hil.config.scenario import build_reference

    scenario = load_scenario("iv_b2_fault_c")
    stack = build_control(scenario, user_law(name), True)
    node = _Node()
    watch = LawWatch(node, name, budget_ns=10**9)
    reference = build_reference(scenario)
    zero = Measurement(np.zeros(3), np.zeros(3))
    for k in range(100):
        out = watch.step(stack, k * 1e-3, zero, reference.sample(k * 1e-3), 1e-3)
        assert out.torque.shape == (3,) and np.isfinite(out.torque).all()
    assert watch.report()["errors"] == 50  # steps 50..99
    events = [e for e in node.events if e["kind"] == "law_error"]
    assert len(events) == 1 and said in events[0]["reason"], events
    assert verdict(node.events)[0] == FAILED_VERDICT
    if name == "InterruptingLaw":
        from hil.core.controllers.base import Interrupts

        Interrupts.seen = True  # the process's own SIGINT (on_sigint, the handler, sets it)
        try:
            with pytest.raises(KeyboardInterrupt):
                watch.step(stack, 0.1, zero, reference.sample(0.1), 1e-3)
        finally:
            Interrupts.seen = False


@pytest.mark.bench
@pytest.mark.parametrize(
    ("name", "kind", "expected"),
    [
        ("RaisingLaw", "law_error", "failed"),
        # the same path as a raise (LawWatch, tested alone above): its bench run is the slow variant
        pytest.param("NanLaw", "command_nonfinite", "failed", marks=pytest.mark.slow),
        ("SlowLaw", "law_overrun", "degraded"),
        ("ExitingLaw", "law_error", "failed"),  # a SystemExit in the law: the client goes on
        pytest.param("WrongBoundLaw", "law_error", "failed", marks=pytest.mark.slow),
    ],
)
def test_a_failing_law_in_the_bench_gets_its_event_and_verdict_and_the_client_goes_on(
    tmp_path, name, kind, expected
):
    from hil.bench.launcher import run_bench
    from hil.bench.options import BenchOptions

    duration = 0.2
    summary = run_bench(
        BenchOptions(scenario="iv_b2_fault_c", duration=duration, mode="lockstep", out=str(tmp_path),
                     controller=user_law(name), record=False)
    )  # fmt: skip
    report = json.loads((tmp_path / "controller.json").read_text())
    # no crashed client: it ran every step and raised nothing (a failed law still makes it exit 3)
    assert report["steps_controlled"] == summary["steps"] == 200
    if expected == "failed":
        assert not report["ok"] and report["error"] == f"the loop failed: {kind}"  # not a traceback
    else:
        assert report["ok"] and report.get("error") is None
    law = report["law"]
    counted = {"law_error": "errors", "command_nonfinite": "nonfinite", "law_overrun": "overruns"}[kind]
    failing_steps = 200 if name == "SlowLaw" else 150
    assert law[counted] == failing_steps
    events = [e for e in summary["events"] if e["kind"] == kind]
    assert len(events) == 1 and events[0]["count"] == 1  # the first; the others within a second are counted
    if name == "SlowLaw":
        assert law["cpu_us"]["p50"] >= 3000 > law["budget_us"]
    else:
        reasons = ("ZeroDivisionError", "non-finite", "SystemExit", "bound of shape (2,)")
        assert any(reason in events[0]["reason"] for reason in reasons), events[0]
        assert np.abs(np.load(tmp_path / "plant.npz")["applied"][60:]).max() == 0.0  # zero torque
    assert verdict(summary["events"])[0] == expected
    assert summary["verdict"] == expected


# --- bad names and tables -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("value", "reason"),
    [
        ("nosuch", "unknown controller 'nosuch'"),
        ("nosuch_pkg.law:Law", "cannot import 'nosuch_pkg.law'"),
        ("hil.core.vectors:Nope", "has no 'Nope'"),
        ("hil.core.vectors:cross", "is not a class"),
        ("hil.core.performance:Funnel", "has no step method"),
        ("missing_file.py:Law", "no file 'missing_file.py'"),
    ],
)
def test_a_bad_controller_option_is_one_line_and_exit_2(capsys, value, reason):
    code, out, err = _sim(capsys, "iv_b2_fault_c", "--controller", value)
    assert code == EXIT_USAGE and len(err.strip().splitlines()) == 1 and reason in err, err
    assert "--controller" in err
    code = cli.main(["run", "--controller", value, "--duration", "0.1", "--no-record"])
    assert code == EXIT_USAGE and reason in capsys.readouterr().err  # refused before any process starts


PARAMS, P = "[controller.parameters]\n", "controller.parameters"


@pytest.mark.parametrize(
    ("table", "field", "reason"),
    [
        (f'law = "{LAW}"\nnam = "x"\n', "controller.nam", "unknown key"),
        ('name = "x"\n', "controller.law", "required field is missing"),
        (f'law = "{LAW}"\n{PARAMS}natural_frequency = 3.0\n', f"{P}.natural_frequency", "unknown key"),
        (f'law = "{LAW}"\n{PARAMS}natural_frequency_rad_s = "x"\n', f"{P}.natural_frequency_rad_s", "number"),
        (f'law = "{LAW}"\n{PARAMS}damping = -1.0\n', f"{P}.<top>", "damping must be > 0"),
        (f'law = "{LAWS}:RaisingLaw"\n{PARAMS}gain = 1.0\n', P, "declares no Parameters"),
        ('law = "nosuch_pkg:Law"\n', "controller.law", "cannot import"),
    ],
)  # fmt: skip
def test_a_bad_controller_table_is_one_line_and_exit_2(example, capsys, table, field, reason):
    path = _scenario_file(example, "[controller]\n" + table)
    code, out, err = _sim(capsys, str(path))
    assert code == EXIT_USAGE and len(err.strip().splitlines()) == 1, err
    assert str(path) in err and f"field '{field}'" in err and reason in err, err
    with pytest.raises(ConfigError):
        load_scenario(path)


def test_a_scenario_that_lists_an_unknown_controller_names_the_field(tmp_path, capsys):
    path = _scenario_file(tmp_path, '[scenario]\ncontrollers = ["fpbsmc", "nosuch"]\n')
    code, out, err = _sim(capsys, str(path))
    assert (
        code == EXIT_USAGE
        and "field 'scenario.controllers.1'" in err
        and "unknown controller 'nosuch'" in err
    )


def test_the_stack_wraps_a_users_law_with_the_smdo_as_it_does_the_papers(example):
    scenario = load_scenario("iv_b2_fault_c")
    choice = resolve_controller(LAW)
    assert not choice.builtin and choice.parameters == choice.law.Parameters()
    on, off = build_control(scenario, LAW, True), build_control(scenario, LAW, False)
    assert on.observer is not None and off.observer is None
    assert sys.modules["pid_feedforward.law"].PidFeedForward is choice.law


def test_a_campaign_spec_with_a_law_that_does_not_import_names_the_field(tmp_path):
    from hil.studies.campaign import load_spec

    spec = tmp_path / "bad.toml"
    spec.write_text(
        '[campaign]\nname = "bad"\n[[sweep]]\nname = "a"\nscenario = ["iv_b2_fault_c"]\n'
        'controller = ["fpbsmc", "nosuch_pkg.law:Law"]\n'
    )
    with pytest.raises(ConfigError) as info:
        load_spec(spec)
    assert info.value.path == str(spec) and info.value.field == "sweep.0.controller.1"
    assert "cannot import 'nosuch_pkg.law'" in info.value.reason


def test_compare_takes_the_laws_parameters_from_a_controller_table(example):
    from hil.studies.compare import compare

    table = f'[controller]\nname = "pid"\nlaw = "{LAW}"\n{PARAMS}natural_frequency_rad_s = 3.0\n'
    path = _scenario_file(example, table)
    runs = {}
    for name, parameters in (("pid", path), (LAW, None)):
        summary = compare(name, "fpbsmc", example / name.replace(":", "_"), jobs=1, log=lambda *_: None,
                          scenarios=("iv_b2_fault_c",), duration=1.0, parameters=parameters)  # fmt: skip
        runs[name] = next(r for r in summary["runs"] if r["controller"] == name and r["smdo"])
    assert summary["parameters"] is None
    assert runs["pid"]["peak_error_after_onset_rad"] > 1.2 * runs[LAW]["peak_error_after_onset_rad"]
    with pytest.raises(ConfigError) as info:
        compare("pid_ff", "fpbsmc", example / "x", parameters=path)  # the table is for "pid"
    assert info.value.field == "controller" and "not for --controller 'pid_ff'" in info.value.reason


# --- a law that diverges, fails in a batch, or cannot be built ------------------------------------


def test_a_diverging_law_scores_inf_and_hil_sim_says_so_and_exits_3(capsys):
    """A finite torque of 1e300 N m (no limit in the paper's scenarios, E4): the plant goes
    non-finite on the first step; no error metric may read 0 and `hil sim` exits 3."""
    from hil.sim.metrics import LOST_RUN_METRICS

    code, out, err = _sim(
        capsys, "iv_b2_fault_c", "--controller", user_law("HugeTorque"), "--duration", "0.1", "--json"
    )
    assert code == EXIT_LOOP_FAILED, err
    assert err.count("diverged at 0.001 s") == 2 and "HugeTorque + SMDO diverged" in err, err
    for m in json.loads(out):  # Python's json reads the Infinity it writes
        assert m["finite"] is False and m["diverged_at_s"] == pytest.approx(0.001)
        lost = [k for k in LOST_RUN_METRICS if m["smdo"] or "estimate" not in k]
        assert all(m[k] == float("inf") for k in lost), {k: m[k] for k in lost}
        assert m["smdo"] or m["fault_estimate_relative_error"] is None


def test_a_diverged_run_fails_every_claim_that_reads_it(tmp_path):
    from hil.studies.compare import compare

    law = user_law("HugeTorque")
    summary = compare(
        law, "fpbsmc", tmp_path, jobs=1, log=lambda *_: None, scenarios=("iv_b1_no_faults",), duration=2.5
    )
    mine, theirs = summary["claims"][law], summary["claims"]["fpbsmc"]
    decided = [c for c in mine if c["reproduced"] is not None]
    assert {c["id"] for c in decided} == {"IV-B1-all-track", "IV-B1-faster", "IV-B1-inside", "IV-B1-final"}
    assert all(c["reproduced"] is False for c in decided), decided
    assert all(c["diverged_runs"] == [f"iv_b1_no_faults {law} smdo=off"] for c in decided), decided
    assert all(c["reproduced"] for c in theirs if c["id"] in {x["id"] for x in decided})  # FPBSMC's hold
    assert "0 of" in (tmp_path / "compare.md").read_text()


def test_a_failing_law_in_a_batch_is_that_runs_failure_and_the_others_go_on():
    sc = load_scenario("iv_b2_fault_c").with_duration(0.2)
    cases = [
        BatchCase(sc, "fpbsmc", True),
        BatchCase(sc, user_law("RaisingLaw"), True),
        BatchCase(sc, user_law("NanLaw"), False),
        BatchCase(sc, user_law("PaperFpbsmc"), True),
    ]
    lines: list[str] = []
    result = BatchSimulator(cases, record=True, log=lines.append).run()
    assert result.fallback["runs"] == 3 and result.fallback["failed_runs"] == 2
    assert "2 of them failed" in lines[0] and "ZeroDivisionError" in lines[0], lines
    good, raised, nan, plugged = result.metrics
    assert good["finite"] and plugged["finite"] and "law_failure" not in good
    assert plugged == compute_metrics(sc, simulate_case(cases[3]))
    for m, kind in ((raised, "law_error"), (nan, "command_nonfinite")):
        assert (
            m["finite"] is False
            and m["law_failure"]["kind"] == kind
            and "t = 0.05 s" in m["law_failure"]["message"]
        )
        assert m["rms_error_after_tf_rad"] == m["time_outside_bound_s"] == float("inf")
    assert np.isnan(result.member(1).attitude).all() and np.isfinite(result.member(0).attitude).all()


def test_the_latency_study_writes_its_report_with_a_failing_law(tmp_path):
    from hil.studies.latency import study

    law = user_law("RaisingLaw")
    summary = study("iv_b2_fault_c", tmp_path, (0.0, 5.0), 0.0, ("fpbsmc", law), 0.2, log=lambda *_: None)
    rows = {(r["controller"], r["delay_ms"]): r for r in summary["rows"]}
    assert rows[("fpbsmc", 5.0)]["finite"] and rows[("fpbsmc", 5.0)]["law_failure"] == ""
    assert not rows[(law, 5.0)]["finite"] and rows[(law, 5.0)]["law_failure"].startswith("law_error: ")
    assert summary["first_delay_outside_bound_ms"][law] == 0.0  # it keeps no bound at any delay
    assert (tmp_path / "report.md").exists() and "law_error" in (tmp_path / "latency.csv").read_text()


@pytest.mark.dask
def test_a_campaign_with_a_failing_law_completes_with_that_runs_failure(tmp_path):
    from hil.studies.campaign import load_spec, read_table, run_campaign

    law = user_law("NanLaw")
    spec_file = tmp_path / "failing.toml"
    spec_file.write_text(
        '[campaign]\nname = "failing"\n\n[[sweep]]\nname = "laws"\nscenario = ["iv_b2_fault_c"]\n'
        f'controller = ["fpbsmc", "{law}", "{user_law("PaperFpbsmc")}"]\nobserver = [true]\nseed = [2]\n'
        "duration_s = 0.2\n"
    )
    manifest = run_campaign(
        load_spec(spec_file), tmp_path / "out", workers=1, progress=False, log=lambda *_: None
    )
    assert manifest["complete"]
    rows = read_table(tmp_path / "out" / "results.csv")
    assert [r["finite"] for r in rows] == [True, False, True]
    assert rows[1]["law_failure"].startswith("command_nonfinite: ") and not rows[0]["law_failure"]
    assert (tmp_path / "out" / "report.md").exists()


BUILD_FAILURES = [
    (user_law("RaisesInInit"), "RuntimeError: no calibration file"),
    (user_law("RaisesInReset"), "KeyError: 'state'"),
    ("hil.core.controllers.base:UserController", "TypeError: Protocols cannot be instantiated"),
]


@pytest.mark.parametrize(("law", "reason"), BUILD_FAILURES)
def test_a_law_that_cannot_be_built_or_reset_is_one_line_and_exit_2(tmp_path, capsys, law, reason):
    commands = [
        ["sim", "iv_b2_fault_c", "--controller", law],
        ["run", "--controller", law, "--duration", "0.1", "--no-record"],
        ["compare", "--controller", law, "--out", str(tmp_path / "cmp")],
        ["latency-study", "--controllers", "fpbsmc", law, "--out", str(tmp_path / "lat")],
    ]
    for argv in commands:
        code = cli.main(argv)
        err = capsys.readouterr().err
        assert code == EXIT_USAGE and len(err.strip().splitlines()) == 1, (argv, err)
        assert law in err and reason in err and "building and resetting the law raised" in err, (argv, err)
    assert not (tmp_path / "cmp").exists() and not (tmp_path / "lat").exists()  # before anything ran
    from hil.studies.campaign import load_spec

    spec = tmp_path / "c.toml"
    spec.write_text(
        '[campaign]\nname = "c"\n[[sweep]]\nname = "a"\nscenario = ["iv_b2_fault_c"]\n'
        f'controller = ["{law}"]\n'
    )
    with pytest.raises(ConfigError) as info:
        load_spec(spec)
    assert info.value.field == "sweep.0.controller.0" and reason in info.value.reason


def test_the_example_runs_from_a_fresh_clone_from_any_directory(tmp_path, monkeypatch, capsys):
    """Without the example installed or on the path: its files name the law by its file, from
    their own directory."""
    from hil.studies.campaign import expand, load_spec

    for module in [m for m in sys.modules if m.split(".")[0] == "pid_feedforward"]:
        monkeypatch.delitem(sys.modules, module)  # imported by an earlier test: not importable here
    assert not any(p.endswith("pid_feedforward") for p in sys.path)
    monkeypatch.chdir(tmp_path)
    scenario = load_scenario(EXAMPLE / "scenario.toml")
    assert scenario.controller.law == f"{EXAMPLE / 'pid_feedforward' / 'law.py'}:PidFeedForward"
    assert type(build_control(scenario, "pid", True).law.user_law).__name__ == "PidFeedForward"
    runs = expand(load_spec(EXAMPLE / "campaign.toml"))
    assert any(r.case.controller.endswith("law.py:PidFeedForward") for r in runs)
    monkeypatch.chdir(ROOT)
    code, out, err = _sim(
        capsys, "examples/pid_feedforward/scenario.toml", "--controller", "pid", "--duration", "0.3"
    )
    assert code == 0 and "pid + SMDO" in out, err


def test_small_refusals(tmp_path, capsys):
    """--jobs 0 for compare; a [controller] table named as a paper's law; a torque not of real numbers."""
    code = cli.main(
        ["compare", "--controller", user_law("PaperFpbsmc"), "--jobs", "0", "--out", str(tmp_path / "c")]
    )
    assert code == EXIT_USAGE and "--jobs: '0': must be an integer >= 1" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()
    path = _scenario_file(tmp_path, f'[controller]\nname = "fpbsmc"\nlaw = "{LAWS}:PaperFpbsmc"\n')
    code, out, err = _sim(capsys, str(path), "--duration", "0.1")
    assert code == EXIT_USAGE and "field 'controller.name'" in err and "a paper's law" in err, err
    sc = load_scenario("iv_b2_fault_c").with_duration(0.01)
    for name in ("StringTorque", "BoolTorque", "ComplexTorque"):
        with pytest.raises(LawFailure) as failure:
            simulate(sc, user_law(name), False)
        assert failure.value.kind == "law_error" and "not a torque of real numbers" in str(failure.value)


def test_a_law_that_blocks_is_its_own_overrun_not_the_hosts_stall():
    """A law that sleeps 3 ms a step spends almost no CPU time, so a CPU budget alone missed it and
    the run blamed the host (host_stall). It gives the CPU up by itself (a voluntary context switch):
    every such step over the budget is a law_overrun, marked blocked. A law that computes within
    its budget is not, however long the host keeps it off the CPU."""
    from controller_client.client import LawWatch
    from hil.config.scenario import build_reference

    scenario = load_scenario("iv_b2_fault_c")
    reference = build_reference(scenario)
    zero = Measurement(np.zeros(3), np.zeros(3))
    for name, expected in (("SleepingLaw", 20), ("PaperFpbsmc", 0)):
        stack = build_control(scenario, user_law(name), True)
        stack.step(0.0, zero, reference.sample(0.0), 1e-3)  # its first-call costs, as the client's warm-up
        stack.reset()
        reference.reset()
        node = _Node()
        watch = LawWatch(node, name, budget_ns=1_000_000)  # 1 ms
        for k in range(20):
            watch.step(stack, k * 1e-3, zero, reference.sample(k * 1e-3), 1e-3)
        report = watch.report()
        # blocked: the law gave up the CPU itself. A law that computes is never blocked (a host that
        # stole its thread's CPU may still make one step a CPU overrun: not what this test is about)
        assert report["overruns_blocked"] == expected, (name, report)
        if expected:
            assert report["overruns"] == expected, (name, report)
            assert report["cpu_us"]["p50"] < 1000  # the CPU budget alone would never have seen it
    blocked = [e for e in node.events if e["kind"] == "law_overrun" and e.get("blocked")]
    assert not blocked  # the computing law, last: never blocked


@pytest.mark.parametrize(
    ("name", "code", "said"),
    [
        ("ExitingLaw", 3, "raised SystemExit: the user's law called exit()"),
        ("InterruptingLaw", 3, "raised KeyboardInterrupt"),
        ("WrongBoundLaw", 3, "returned a bound of shape (2,), not (3,)"),
        ("ExitingAtBuild", 2, "building and resetting the law raised SystemExit"),
        ("InterruptingAtReset", 2, "raised KeyboardInterrupt in reset"),
    ],
)
def test_hil_sim_takes_a_laws_exit_interrupt_or_wrong_bound_as_its_failure(capsys, name, code, said):
    """In process as on the bench: an exit() in a law used to end `hil sim` silently with exit 0,
    its own KeyboardInterrupt with a traceback, and a (2,) bound went through. Now each is the law's
    failure: one line, exit 3 (in the run) or 2 (building or resetting it)."""
    argv = ["sim", "iv_b2_fault_c", "--controller", user_law(name), "--smdo", "off", "--duration", "0.1"]
    assert cli.main(argv) == code
    err = capsys.readouterr().err.strip()
    assert said in err and "Traceback" not in err and len(err.splitlines()) == 1, err
