"""The launcher names the process that died first, stops the others before it kills anything, and
keeps every report: real processes on 127.0.0.1, one killed mid-run with SIGKILL.

- the plant killed: ``hil run`` exits 4 (EXIT_PEER_DIED), names the plant with its signal, and
  the controller's and the bridge's reports (with their own view of the dead plant) are in the
  summary, whose verdict is failed;
- a controller sent SIGTERM mid-run writes its report all the same, and run_bench raises
  RunFailed with the summary and exit code 4;
- pure: which exit came first, and how an exit status reads.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
from host_load import EXIT_S, READY_S

from hil.bench.launcher import RunFailed, _first_dead, run_bench
from hil.bench.options import BenchOptions
from hil.realtime import health


def test_the_first_death_is_the_first_seen_and_a_chosen_exit_is_not_a_death():
    exits = {"controller": (0, 1.0), "plant": (-9, 1.2), "bridge": (1, 1.5)}
    assert _first_dead(exits) == "plant"  # the controller's exit 0 is not a death
    assert _first_dead({"plant": (3, 1.0), "controller": (0, 1.1)}) is None  # 3: the loop failed, said so
    # seen in the same poll: the order of the loop decides (the plant feeds the others)
    assert _first_dead({"bridge": (-15, 2.0), "plant": (-9, 2.0)}) == "plant"
    assert _first_dead({"recorder": (-9, 0.5), "bridge": (-9, 0.7)}) == "bridge"  # the recorder is no loop
    assert health.describe_exit(-9) == "exit -9, killed by SIGKILL"
    assert health.describe_exit(3).startswith("exit 3, the run ended, and its verdict is failed")
    assert health.exit_code("failed") == 3 and health.exit_code("degraded") == 0
    assert health.exit_code("healthy", died=True) == 4


def _options(tmp_path, **kw):
    return BenchOptions(scenario="demo_realtime", out=str(tmp_path / "run"), rerun="off", record=False, **kw)


@pytest.mark.bench
def test_a_killed_plant_is_named_and_the_others_reports_are_kept(tmp_path):
    """kill -9 the plant mid-run: hil run exits 4 and names the plant; the controller and the
    bridge noticed the silence by their own timeouts and wrote their reports (the old launcher
    named the controller, 'did not stop when told to', and SIGKILLed it: no report)."""
    run = tmp_path / "run"
    command = [sys.executable, "-m", "hil.cli", "run", "--scenario", "demo_realtime", "--duration", "3",
               "--out", str(run), "--rerun", "off", "--no-record"]  # fmt: skip
    started = time.monotonic()
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        plant_pid = None
        while plant_pid is None and time.monotonic() - started < READY_S and proc.poll() is None:
            time.sleep(0.05)
            if (run / "plant.log").exists() and (run / ".plant.rows").exists():
                rows = (run / ".plant.rows").stat().st_size
                if rows > 0:  # the first block (1024 steps) is on disk: the run is going
                    plant_pid = _pid_of("plant_server.server", run)
        assert plant_pid is not None, "the run did not start"
        os.kill(plant_pid, signal.SIGKILL)
        killed = time.monotonic()
        out, err = proc.communicate(timeout=2 * EXIT_S)
        exited_s = time.monotonic() - killed
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == health.EXIT_PEER_DIED, (out, err)
    assert "plant died first (exit -9, killed by SIGKILL)" in err
    assert out.splitlines()[1].startswith("verdict: failed (process_died:")
    summary = json.loads((run / "summary.json").read_text())
    assert summary["verdict"] == "failed" and list(summary)[:2] == ["verdict", "verdict_reasons"]
    died = [e for e in summary["events"] if e["kind"] == "process_died"]
    assert [(e["process"], e["exit_code"], e["first"]) for e in died] == [("plant", -9, True)]
    if not summary["steps"]:  # its log died with it: said so, not "it ran no step"
        assert any("the plant died before it wrote its log" in r for r in summary["verdict_reasons"])
    for name in ("controller", "bridge"):  # their reports are there, and they saw the plant go
        process = summary["processes"][name]
        assert process["exit_code"] == 0 and process["ok"], (name, process)
    kinds = {(e["process"], e["kind"]) for e in summary["events"]}
    assert ("controller", "plant_silent") in kinds and ("bridge", "controller_silent") in kinds
    assert summary["processes"]["plant"]["exit_code"] == -9
    assert not list(run.glob(".*.reserve"))  # the dead plant's reserved report space is cleaned up
    # it did not hang: it gave the others their grace and stopped them (from the kill: a slow
    # start on a loaded host is not the launcher's)
    assert exited_s < EXIT_S, exited_s


def _pid_of(module: str, run) -> int | None:
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            cmdline = open(f"/proc/{entry}/cmdline", "rb").read().split(b"\0")
        except OSError:
            continue
        words = [w.decode(errors="replace") for w in cmdline]
        if module in words and str(run) in words:
            return int(entry)
    return None


@pytest.mark.bench
def test_run_bench_raises_with_the_summary_and_exit_code_4(tmp_path):
    """The controller is sent SIGTERM mid-run: it is named, its report (written on SIGTERM) says
    why it stopped, and run_bench raises RunFailed carrying the summary."""
    bench_started = {}

    def log(line):
        bench_started["line"] = line

    import threading

    def killer():
        deadline = time.monotonic() + READY_S
        while time.monotonic() < deadline:
            pid = _pid_of("controller_client.client", tmp_path / "run")
            if pid and (tmp_path / "run" / "plant.log").exists() and "line" in bench_started:
                time.sleep(0.8)
                os.kill(pid, signal.SIGTERM)
                return
            time.sleep(0.05)

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    with pytest.raises(RunFailed) as info:
        run_bench(_options(tmp_path, duration=2.0), log=log)
    thread.join(5)
    assert info.value.exit_code == health.EXIT_PEER_DIED
    assert str(info.value).startswith("controller died first (exit 1")
    summary = info.value.summary
    # SIGTERM became a report: the controller's own, with why it stopped
    assert summary["processes"]["controller"]["error"] == "terminated by SIGTERM"
    assert summary["verdict"] == "failed"
