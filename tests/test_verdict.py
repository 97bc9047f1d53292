"""The verdict of a run and the exit code it gives.

- pure: every reason the verdict knows, from synthetic summaries (a run that did no step, a
  non-finite value in the logged arrays, the failsafe held past its limit, a process that died
  or exited non-zero, host stalls, skipped periods, log write failures, the events of every
  process); its ordering (failed first) and the printed first line;
- the time in failsafe counts as time outside the bound, from the plant's own per-step flag or,
  without one, rebuilt from its watchdog events;
- real processes: a controller stopped (SIGSTOP) for 200 ms in a real-time run: the loop
  recovers and the verdict is ``degraded``, neither ``failed`` nor ``healthy``; the bridge
  stopped for 1 s holds the plant in failsafe past its limit: ``failed``, ``hil run`` exits 3;
  a plant whose state goes non-finite (injected) gives ``failed`` and exit 3.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil.bench.launcher import Bench
from hil.bench.options import BenchOptions
from hil.bench.summary import (
    _count_failsafe_as_outside,
    failsafe_steps,
    judge,
    loop_integrity,
    print_summary,
    set_verdict,
)
from hil.config.scenario import load_scenario
from hil.io.protocol import ControlCode
from hil.realtime import health
from hil.realtime.timing import STALL_MS

ROOT = Path(__file__).resolve().parents[1]


def _clean() -> dict:
    """The summary of a run with nothing to say against it."""
    return {
        "steps": 2000,
        "mode": "realtime",
        "events": [],
        "processes": {
            n: {"exit_code": 0, "ok": True, "error": None} for n in ("plant", "controller", "bridge")
        },
        "loop": {
            "failsafe_s": 0.0,
            "failsafe_longest_s": 0.0,
            "failsafe_limit_s": 0.5,
            "first_nonfinite_step": {"truth": None, "applied": None},
        },
        "longest_stall_ms": 2.0,
        "skipped_periods": 0,
    }


def _with(**changes) -> dict:
    summary = _clean()
    for key, value in changes.items():
        if key in summary["loop"] and key != "steps":
            summary["loop"][key] = value
        else:
            summary[key] = value
    return summary


def _event(kind: str, process: str = "plant") -> dict:
    return {"kind": kind, "process": process, "sim_time_s": 1.0, "wall_time_ns": 0}


def test_a_clean_run_is_healthy():
    assert judge(_clean()) == ("healthy", [])


FAILED_CASES = {
    "no steps": (_with(steps=0), "no steps"),
    "non-finite truth": (_with(first_nonfinite_step={"truth": 812, "applied": None}), "from step 812"),
    "non-finite applied torque": (_with(first_nonfinite_step={"truth": None, "applied": 5}), "applied"),
    "failsafe past its limit": (_with(failsafe_s=0.7, failsafe_longest_s=0.6), "failsafe_limit:"),
    "a process that died": (_with(events=[_event("process_died", "plant")]), "process_died:"),
    "the state non-finite": (_with(events=[_event("state_nonfinite")]), "state_nonfinite:"),
    "a peer locked out": (_with(events=[_event("peer_locked_out", "controller")]), "peer_locked_out:"),
    "a command non-finite": (_with(events=[_event("command_nonfinite", "controller")]), "command_nonfinite"),
}


@pytest.mark.parametrize("case", FAILED_CASES)
def test_each_reason_for_a_failed_verdict(case):
    summary, text = FAILED_CASES[case]
    verdict, reasons = judge(summary)
    assert verdict == "failed", reasons
    assert text in reasons[0], reasons


def test_a_process_that_exited_non_zero_fails_the_run_and_says_how():
    summary = _clean()
    summary["processes"]["bridge"] = {"exit_code": -9, "ok": False, "error": "no report written (killed?)"}
    summary["processes"]["controller"] = {"exit_code": 1, "ok": False, "error": "RuntimeError: boom"}
    verdict, reasons = judge(summary)
    assert verdict == "failed"
    assert "bridge ended with exit -9, killed by SIGKILL: no report written (killed?)" in reasons
    assert any(r.startswith("controller ended with exit 1") and "RuntimeError: boom" in r for r in reasons)
    # the launcher's process_died event already names it: said once, not twice
    summary["events"] = [_event("process_died", "bridge")]
    assert not any(r.startswith("bridge ended") for r in judge(summary)[1])


DEGRADED_CASES = {
    "time in failsafe": (_with(failsafe_s=0.12, failsafe_longest_s=0.1), "failsafe: the plant applied"),
    "a host stall": (_with(longest_stall_ms=STALL_MS), "host_stall:"),
    "skipped periods": (_with(skipped_periods=3), "skipped 3 periods"),
    "a log write failed": (_with(events=[_event("log_write_failed", "controller")]), "log_write_failed:"),
    "the recorder could not write": (
        _with(recording={"write_error": "x.mcap: No space left on device", "exit_code": 1}),
        "recorder: x.mcap: No space left on device",
    ),
    "the recorder lost copies": (
        _with(recording={"missing": {"state": 1740, "command": 0, "delivered": 660}, "exit_code": 0}),
        "recording_incomplete: the MCAP lacks datagrams that their senders sent (the recorder lost "
        "copies) (lacks 1740 state, 660 delivered)",
    ),
    "the summary could not be written": (
        _with(write_errors=["cannot write s.json: No space left on device"]),
        "cannot write s.json",
    ),
    "a watchdog": (_with(events=[_event("watchdog")]), "watchdog:"),
    "a torque rejected": (_with(events=[_event("torque_rejected")]), "torque_rejected:"),
    "a measurement rejected": (_with(events=[_event("measurement_rejected", "controller")]), "measurement"),
    "an observer reset": (_with(events=[_event("observer_reset", "controller")]), "observer_reset:"),
    "a resynchronised peer": (_with(events=[_event("peer_resynchronised", "bridge")]), "peer_resync"),
}


@pytest.mark.parametrize("case", DEGRADED_CASES)
def test_each_reason_for_a_degraded_verdict(case):
    summary, text = DEGRADED_CASES[case]
    verdict, reasons = judge(summary)
    assert verdict == "degraded", reasons
    assert len(reasons) == 1 and text in reasons[0], reasons


def test_what_the_mcap_lacks_is_each_links_sent_minus_its_recorded_messages():
    from hil.bench.summary import recording_missing

    links = {"state": {"sent": 3000}, "command": {"sent": 1120}, "delivered": {"sent": 0}}
    messages = {"/plant/state": 1257, "/controller/command": 1121, "/plant/timing": 3000}
    # a duplicate recorded twice never makes a negative; a sender without a report is not judged
    assert recording_missing(links, messages) == {"state": 1743, "command": 0}
    assert judge(_with(recording={"missing": {"state": 0, "command": 0}, "exit_code": 0})) == ("healthy", [])


def test_below_the_stall_line_and_informational_events_leave_a_run_healthy():
    summary = _with(longest_stall_ms=STALL_MS - 0.1, events=[_event("reset"), _event("plant_recovered")])
    assert judge(summary) == ("healthy", [])
    lockstep = _with(longest_stall_ms=None, mode="lockstep")
    assert judge(lockstep) == ("healthy", [])


def test_the_worst_reason_decides_and_comes_first_and_the_first_printed_line_states_it():
    summary = _with(
        skipped_periods=2,
        events=[_event("watchdog"), _event("watchdog"), _event("state_nonfinite")],
    )
    set_verdict(summary)
    assert list(summary)[:2] == ["verdict", "verdict_reasons"]
    assert summary["verdict"] == "failed"
    assert summary["verdict_reasons"][0].startswith("state_nonfinite:")
    assert "watchdog: the plant's watchdog applied the failsafe (2x, plant)" in summary["verdict_reasons"]
    lines: list[str] = []
    summary.update(rate_hz=1000.0, time_scale=1.0, overruns=0, missed_frames=0, links={}, failsafe_events=[])
    summary.update(lateness_us=None, execution_us=None, loop_latency_us=None, run_dir="d")
    print_summary(summary, lines.append)
    assert lines[0].startswith("verdict: failed (state_nonfinite:")
    assert "2 skipped periods" in lines[1]  # printed now (it was left out)
    assert health.exit_code(summary["verdict"]) == health.EXIT_LOOP_FAILED


def test_failsafe_steps_come_from_the_plants_flag_or_from_its_watchdog_events():
    h = 0.001
    plant = {"step": np.arange(1000), "applied_step": np.arange(1000) - 1}
    events = [
        {"kind": "watchdog", "step": 200, "sim_time_s": 0.2, "wall_time_ns": 1},
        {"kind": "watchdog_recovered", "step": 150, "sim_time_s": 0.35, "wall_time_ns": 2},
        {"kind": "watchdog", "step": 900, "sim_time_s": 0.9, "wall_time_ns": 3},  # never recovered
        {"kind": "missed_frame", "step": 10, "sim_time_s": 0.01, "wall_time_ns": 4},
    ]
    flag, source = failsafe_steps(plant, events, h)
    assert source.startswith("derived")
    assert flag[200:350].all() and not flag[199] and not flag[350]
    assert flag[900:].all() and flag[10] and np.count_nonzero(flag) == 150 + 100 + 1
    own = np.zeros(1000, bool)
    own[5:8] = True
    flag, source = failsafe_steps({**plant, "failsafe": own}, events, h)
    assert source == "plant.npz" and np.array_equal(flag, own)


def test_time_in_failsafe_counts_as_time_outside_the_bound():
    scenario = load_scenario("demo_realtime").with_duration(1.0)
    outside = np.zeros(1000, bool)
    outside[100:110] = True
    failsafe = np.zeros(1000, bool)
    failsafe[105:305] = True  # overlaps the breach: counted once
    tracking = {"time_outside_bound_s": 0.01}
    both = _count_failsafe_as_outside(tracking, outside, failsafe, scenario)
    assert np.count_nonzero(both) == 205
    assert tracking["time_outside_bound_s"] == pytest.approx(0.205)
    assert tracking["time_in_failsafe_s"] == pytest.approx(0.2)


def test_the_logged_arrays_are_checked_whatever_the_events_said(tmp_path):
    """A NaN in the plant's logged truth or applied torque fails the run although no process
    recorded anything; the failsafe figures come from the same arrays."""
    n = 500
    truth = np.zeros((n, 7, 3))
    applied = np.zeros((n, 3))
    applied[321, 2] = np.inf
    truth[400:, 0, 0] = np.nan
    np.savez(
        tmp_path / "plant.npz", step=np.arange(n), truth=truth, applied=applied, applied_step=np.arange(n) - 1
    )
    events = [{"kind": "watchdog", "step": 100, "sim_time_s": 0.1, "process": "plant", "wall_time_ns": 1}]
    loop, flag = loop_integrity(tmp_path, {"failsafe_limit_ms": 200.0}, events, 0.001)
    assert loop["first_nonfinite_step"] == {"truth": 400, "applied": 321}
    assert loop["failsafe_s"] == pytest.approx(0.4) and loop["failsafe_longest_s"] == pytest.approx(0.4)
    assert loop["failsafe_limit_s"] == pytest.approx(0.2)
    verdict, reasons = judge(_with(loop=loop))
    assert verdict == "failed"
    assert {r.split(":")[0] for r in reasons} >= {"non-finite truth", "non-finite applied", "failsafe_limit"}
    assert loop_integrity(tmp_path / "none", {}, [], 0.001) == (None, None)


# --- real processes ---------------------------------------------------------------------------


def _options(tmp_path, **kw):
    return BenchOptions(scenario="demo_realtime", out=str(tmp_path / "run"), rerun="off", record=False, **kw)


def _stop_for(bench: Bench, name: str, seconds: float, after_s: float) -> None:
    time.sleep(after_s)
    pid = bench.procs[name].pid
    os.kill(pid, signal.SIGSTOP)
    time.sleep(seconds)
    os.kill(pid, signal.SIGCONT)


@pytest.mark.bench
def test_a_controller_stopped_for_200_ms_degrades_the_run_and_the_loop_recovers(tmp_path):
    bench = Bench(_options(tmp_path, duration=2.0))
    bench.start()
    bench.control(ControlCode.START)
    _stop_for(bench, "controller", 0.2, after_s=1.0)
    bench.wait()
    summary = bench.collect()
    assert bench.failure is None, bench.failure
    if summary["loop"]["failsafe_longest_s"] > 0.45 and summary["longest_stall_ms"] > 450:
        # the host stalled the loop for far longer than the 200 ms stop: not this test's question
        pytest.skip(f"the host stalled the loop for {summary['longest_stall_ms']:.0f} ms around the stop")
    assert summary["verdict"] == "degraded", summary["verdict_reasons"]
    kinds = [e["kind"] for e in summary["events"] if e["process"] == "plant"]
    # the stop fired the watchdog; the loop closed again afterwards
    assert "watchdog" in kinds and kinds.index("watchdog_recovered") > kinds.index("watchdog"), kinds
    assert summary["longest_stall_ms"] >= 150
    assert 0.05 < summary["loop"]["failsafe_s"] < 0.5  # under the 0.5 s limit: degraded, not failed
    assert summary["tracking"]["time_in_failsafe_s"] == pytest.approx(summary["loop"]["failsafe_s"])
    assert summary["tracking"]["time_outside_bound_s"] >= summary["loop"]["failsafe_s"]
    assert summary["steps"] == 2000 and all(p["exit_code"] == 0 for p in summary["processes"].values())


def _hil_run(tmp_path, *args, env=None) -> subprocess.CompletedProcess:
    run = tmp_path / "run"
    command = [
        sys.executable,
        "-m",
        "hil.cli",
        "run",
        "--out",
        str(run),
        "--rerun",
        "off",
        "--no-record",
        *args,
    ]
    return subprocess.run(command, capture_output=True, text=True, timeout=180, env=env)


@pytest.mark.bench
def test_a_bridge_stopped_past_the_failsafe_limit_fails_the_run_with_exit_3(tmp_path):
    """1 s without a delivered torque: the plant is held in failsafe for about 0.9 s, past the
    0.5 s limit. The old bench exited 0 and reported the bound kept."""
    run = tmp_path / "run"
    command = [sys.executable, "-m", "hil.cli", "run", "--scenario", "demo_realtime", "--duration", "2.5",
               "--out", str(run), "--rerun", "off", "--no-record"]  # fmt: skip
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        pid = None
        deadline = time.monotonic() + 90
        while pid is None and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
            if (run / ".plant.rows").exists() and (run / ".plant.rows").stat().st_size > 0:
                pid = _pid("servo_bridge.bridge", run)
        assert pid is not None, "the run did not start"
        os.kill(pid, signal.SIGSTOP)
        time.sleep(1.0)
        os.kill(pid, signal.SIGCONT)
        out, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == health.EXIT_LOOP_FAILED, (out, err)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["verdict"] == "failed"
    assert summary["verdict_reasons"][0].startswith("failsafe_limit:"), summary["verdict_reasons"]
    assert summary["loop"]["failsafe_longest_s"] > 0.5
    assert summary["tracking"]["time_outside_bound_s"] >= summary["loop"]["failsafe_longest_s"]
    assert out.splitlines()[1].startswith("verdict: failed (failsafe_limit:")


def _pid(module: str, run: Path) -> int | None:
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                words = open(f"/proc/{entry}/cmdline", "rb").read().decode(errors="replace").split("\0")
            except OSError:
                continue
            if module in words and str(run) in words:
                return int(entry)
    return None


INJECT = """
import os
if os.environ.get("HIL_TEST_NAN_AT"):
    from hil.core.plants.nine_dof import NineDofPlant

    # the plant server's step (the step and its envelope check in one call): from the 600th
    # on, the state it steps is NaN, so the state it checks is too
    _advance, _calls, _at = NineDofPlant.advance_checked, [0], int(os.environ["HIL_TEST_NAN_AT"])

    def advance_checked(self, torque, tau_d, dt, limits):
        _calls[0] += 1
        if _calls[0] >= _at:
            self.state = self.state * float("nan")
        return _advance(self, torque, tau_d, dt, limits)

    NineDofPlant.advance_checked = advance_checked
"""


@pytest.mark.bench
def test_a_plant_gone_non_finite_fails_the_run_with_exit_3(tmp_path):
    """The plant's state goes NaN mid-run (injected into the plant process at its 600th step, a
    real-time run): the old bench exited 0. Now the logged truth is checked (and, with the plant's
    own state gate, its event): failed, exit 3."""
    inject = tmp_path / "inject"
    inject.mkdir()
    (inject / "sitecustomize.py").write_text(INJECT)
    env = {**os.environ, "PYTHONPATH": f"{inject}{os.pathsep}{ROOT}", "HIL_TEST_NAN_AT": "600"}
    result = _hil_run(tmp_path, "--scenario", "demo_realtime", "--duration", "1.5", env=env)
    assert result.returncode == health.EXIT_LOOP_FAILED, (result.stdout, result.stderr)
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["verdict"] == "failed"
    # the plant's own state gate stops the run at the step before the NaN is logged; without it,
    # the summary finds the NaN in the logged truth
    first = summary["loop"]["first_nonfinite_step"]["truth"]
    stopped = [e for e in summary["events"] if e["kind"] == "state_nonfinite"]
    assert stopped or (first is not None and 590 <= first <= 600), summary["loop"]
    assert not stopped or 590 <= stopped[0]["step"] <= 600, stopped
    assert any("non-finite truth" in r or r.startswith("state_nonfinite") for r in summary["verdict_reasons"])
    assert result.stdout.splitlines()[1].startswith("verdict: failed")


@pytest.mark.bench
@pytest.mark.parametrize(
    ("module", "peer_option", "reason"),
    [
        ("servo_bridge.bridge", "--plant", "no command from the controller"),
        ("controller_client.client", "--bridge", "no state from the plant"),
    ],
)
def test_a_process_that_gives_up_on_a_silent_peer_stops_cleanly_with_a_failed_loop(
    tmp_path, module, peer_option, reason
):
    """A bridge (or a controller) whose peer never speaks gives up after --start-timeout-s (the
    wait for a first datagram; --exit-after-s counts after it): it used to raise (a traceback, exit
    1, the launcher then called it dead, and its link counters were lost). Now it records
    ``peer_lost``, writes its whole report and exits 3."""
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    done = subprocess.run(
        [sys.executable, "-m", module, "--scenario", "demo_realtime", "--bind", "127.0.0.1:0",
         peer_option, "127.0.0.1:9", "--exit-after-s", "1", "--start-timeout-s", "1", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=60, env=env,
    )  # fmt: skip
    assert done.returncode == health.EXIT_LOOP_FAILED, done.stderr[-2000:]
    assert "Traceback" not in done.stderr
    name = "bridge" if module.startswith("servo") else "controller"
    report = json.loads((tmp_path / f"{name}.json").read_text())
    lost = [e for e in report["events"] if e["kind"] == "peer_lost"]
    assert len(lost) == 1 and lost[0]["reason"] == reason
    assert report["links"] and report["error"] == "the loop failed: peer_lost"
