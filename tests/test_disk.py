"""No disk on the real-time path: a log write that fails or stalls never stops the loop.

Real write errors, no mock: ``/dev/full`` (every write fails with ENOSPC, as on a full disk), a
pipe nobody reads (a write that never returns: a stalled disk), and, where this machine allows an
unprivileged user and mount namespace (``unshare -rm``), a real tmpfs that fills up during a
``hil run`` and a read-only tmpfs for the MCAP file (EROFS).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from hil.bench.launcher import RunRefused, run_bench
from hil.bench.options import BenchOptions
from hil.realtime import health
from hil.realtime.node import BLOCK_ROWS, Node, RowLog, row_log

ROOT = Path(__file__).resolve().parents[1]
NAMES = [("step", 1), ("x", 3)]


def _fill(log: RowLog, n: int) -> None:
    for k in range(n):
        log.append(k, (k, 2 * k, 3 * k))


def test_rows_round_trip_through_the_writer_thread(tmp_path):
    log = RowLog(tmp_path / ".a.rows", NAMES)
    _fill(log, 3 * BLOCK_ROWS + 17)  # whole blocks and a partial one
    rows = log.read()
    assert np.array_equal(rows["step"], np.arange(3 * BLOCK_ROWS + 17))
    assert np.array_equal(
        rows["x"][-1], [3 * BLOCK_ROWS + 16, 2 * (3 * BLOCK_ROWS + 16), 3 * (3 * BLOCK_ROWS + 16)]
    )
    assert log.status()["rows_dropped"] == 0 and log.error is None
    assert not (tmp_path / ".a.rows").exists()


def test_a_full_disk_is_one_error_and_the_rows_stay_in_memory(tmp_path):
    """/dev/full: the kernel fails the writer's first write with ENOSPC. The log calls back once,
    keeps every row in memory, and returns them all (the old log raised in append)."""
    (tmp_path / ".b.rows").symlink_to("/dev/full")
    errors: list[tuple[str, float]] = []
    log = RowLog(tmp_path / ".b.rows", NAMES, on_error=lambda e, step: errors.append((e, step)))
    _fill(log, 5 * BLOCK_ROWS)
    rows = log.read()
    assert len(errors) == 1 and "No space left on device (ENOSPC)" in errors[0][0] and errors[0][1] == 0.0
    assert np.array_equal(rows["step"], np.arange(5 * BLOCK_ROWS))
    assert log.status() == {
        "rows": 5 * BLOCK_ROWS,
        "rows_on_disk": 0,
        "rows_kept_in_memory": 5 * BLOCK_ROWS,
        "rows_dropped": 0,
        "error": errors[0][0],
    }


def test_past_its_memory_bound_the_log_drops_the_newest_rows_and_counts_them(tmp_path):
    (tmp_path / ".c.rows").symlink_to("/dev/full")
    limit_mb = 2.5 * BLOCK_ROWS * 4 * 8 / 1e6  # room for two and a half blocks
    log = RowLog(tmp_path / ".c.rows", NAMES, memory_limit_mb=limit_mb)
    _fill(log, 10 * BLOCK_ROWS)
    rows = log.read()
    kept = len(rows["step"])
    assert kept == 2 * BLOCK_ROWS and np.array_equal(rows["step"], np.arange(kept))  # a prefix of the run
    assert log.rows_dropped == 10 * BLOCK_ROWS - kept


def test_a_write_that_never_returns_does_not_block_the_real_time_side(tmp_path):
    """The file is a pipe that nobody reads: the writer thread blocks in write() as on a stalled
    disk. append() goes on at memory speed; the rows beyond the bound are counted as dropped."""
    read_end, write_end = os.pipe()
    (tmp_path / ".d.rows").symlink_to(f"/proc/{os.getpid()}/fd/{write_end}")
    limit_mb = 4 * BLOCK_ROWS * 4 * 8 / 1e6
    (tmp_path / ".n.rows").symlink_to("/dev/null")  # the same appends into a file that never blocks
    free = RowLog(tmp_path / ".n.rows", NAMES, memory_limit_mb=limit_mb)
    start = time.perf_counter()
    _fill(free, 40 * BLOCK_ROWS)
    free_s = time.perf_counter() - start
    free.read()
    log = RowLog(tmp_path / ".d.rows", NAMES, memory_limit_mb=limit_mb)
    start = time.perf_counter()
    _fill(log, 40 * BLOCK_ROWS)  # 2.5 MB into a 64 kB pipe
    elapsed = time.perf_counter() - start
    assert log.dropping and log.rows_dropped > 30 * BLOCK_ROWS
    drained = bytearray()

    def drain():
        while chunk := os.read(read_end, 1 << 16):
            drained.extend(chunk)

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    rows = log.read()
    os.close(write_end)
    reader.join(5)
    os.close(read_end)
    assert np.array_equal(rows["step"], np.arange(len(rows["step"])))  # a prefix, whatever reached the pipe
    assert len(drained) == log.rows_on_disk * 4 * 8
    # 40,960 appends: the old log wrote into a 64 kB buffer and blocked on the pipe at row ~2,000.
    # Judged against the same appends into /dev/null, timed in this test: a loaded host slows both
    assert elapsed < 5.0 + 10 * free_s, (elapsed, free_s)


def test_a_node_records_one_log_write_failed_event_and_exits_0(tmp_path):
    node = Node("plant", tmp_path)
    node.step_s = 0.001
    (tmp_path / ".plant.rows").symlink_to("/dev/full")
    log = row_log(tmp_path, "plant", NAMES)

    def main():
        _fill(log, 3 * BLOCK_ROWS)
        assert len(log.read()["step"]) == 3 * BLOCK_ROWS
        node.save_arrays(x=np.zeros(3))
        return 0

    assert node.run_guarded(main) == health.EXIT_OK
    report = json.loads((tmp_path / "plant.json").read_text())
    events = [e for e in report["events"] if e["kind"] == "log_write_failed"]
    assert len(events) == 1 and "ENOSPC" in events[0]["error"]
    assert report["row_logs"]["plant"]["rows_kept_in_memory"] == 3 * BLOCK_ROWS
    assert not (tmp_path / ".plant.json.reserve").exists()


def test_a_failed_event_makes_the_process_exit_3_and_sigterm_still_writes_the_report(tmp_path):
    node = Node("controller", tmp_path)

    def main():
        node.event("command_nonfinite", 1.0)
        return 0

    assert node.run_guarded(main) == health.EXIT_LOOP_FAILED
    report = json.loads((tmp_path / "controller.json").read_text())
    assert report["exit_code"] == 3 and not report["ok"] and "command_nonfinite" in report["error"]
    script = (
        "import os, signal, time; from hil.realtime.node import Node\n"
        f"node = Node('bridge', {str(tmp_path)!r})\n"
        "def main():\n    os.kill(os.getpid(), signal.SIGTERM); time.sleep(5); return 0\n"
        "raise SystemExit(node.run_guarded(main))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", script], env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=60
    )
    assert result.returncode == health.EXIT_CRASH
    assert json.loads((tmp_path / "bridge.json").read_text())["error"] == "terminated by SIGTERM"


# --- real file systems (an unprivileged mount namespace) ---------------------------------------


def _namespaces() -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-rm", "true"], capture_output=True, timeout=30)
    return probe.returncode == 0


needs_namespaces = pytest.mark.skipif(
    not _namespaces(), reason="no unprivileged mount namespace (unshare -rm)"
)


@needs_namespaces
@pytest.mark.bench
def test_a_disk_that_fills_during_the_run_is_a_degraded_verdict_not_a_dead_loop(tmp_path):
    """The run directory is a 12 MB tmpfs; once the plant's first rows are on it, a filler takes
    every byte left. The old plant died at its next buffer flush (step ~1,321) and hil run failed
    with a JSONDecodeError. Now: every step runs, each process records log_write_failed, the
    reports and the summary (space reserved before the start) are written, the verdict is
    degraded and hil run exits 0. The plant's rows that could not be written stay in memory."""
    mount = tmp_path / "disk"
    mount.mkdir()
    run = mount / "run"
    script = (
        f"mount -t tmpfs -o size=12m tmpfs {mount} || exit 99\n"
        f"(while [ ! -s {run}/.plant.rows ]; do sleep 0.02; done; "
        f"dd if=/dev/zero of={mount}/filler bs=64k 2>/dev/null; df -k {mount} > {tmp_path}/df) &\n"
        f"{sys.executable} -m hil.cli run --scenario demo_realtime --duration 2.5 --out {run} "
        f"--rerun off --no-record > {tmp_path}/out 2> {tmp_path}/err\n"
        f"echo $? > {tmp_path}/rc\n"
        f"cp {run}/summary.json {tmp_path}/summary.json\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    subprocess.run(["unshare", "-rm", "sh", "-c", script], env=env, timeout=240, check=True)
    rc = int((tmp_path / "rc").read_text())
    out, err = (tmp_path / "out").read_text(), (tmp_path / "err").read_text()
    assert "100%" in (tmp_path / "df").read_text()  # the disk really was full
    assert rc == health.EXIT_OK, (out, err)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["steps"] == 2500  # the loop went on to the end
    assert summary["links"]["state"]["received"] >= 2400
    assert all(p["exit_code"] == 0 for p in summary["processes"].values()), summary["processes"]
    # the plant's rows filled the disk first; the others may find room again at the end, when
    # the plant's row file is removed (each either wrote its rows or recorded the failure)
    failed = {e["process"] for e in summary["events"] if e["kind"] == "log_write_failed"}
    assert "plant" in failed
    error = next(e["error"] for e in summary["events"] if e["kind"] == "log_write_failed")
    assert error.endswith(".rows: No space left on device (ENOSPC)") and "/.plant" in error, error
    assert summary["verdict"] == "degraded" and summary["verdict_reasons"][0].startswith("log_write_failed:")
    assert out.splitlines()[1].startswith("verdict: degraded (log_write_failed:")


@needs_namespaces
@pytest.mark.bench
def test_a_read_only_run_directory_or_mcap_location_is_one_line_before_the_run_starts(tmp_path):
    """EROFS, from a tmpfs remounted read-only: hil run, whose MCAP goes inside its run directory
    (RUN/RUN.mcap), says so in one line (exit 2) before any process starts; the recorder alone
    (hil record --mcap) says the same, without a traceback (the old recorder printed its raw
    traceback)."""
    ro = tmp_path / "ro"
    ro.mkdir()
    script = (
        f"mount -t tmpfs -o size=1m tmpfs {ro} && mkdir {ro}/run && mount -o remount,ro {ro} || exit 99\n"
        f"{sys.executable} -m hil.cli run --duration 1 --out {ro}/run --rerun off "
        f"> {tmp_path}/out 2> {tmp_path}/err; echo $? > {tmp_path}/rc\n"
        f"ls -A {ro}/run > {tmp_path}/ls\n"
        f"{sys.executable} -m hil.cli record --mcap {ro}/x.mcap --bind 127.0.0.1:0 --rerun off "
        f"> {tmp_path}/rout 2> {tmp_path}/rerr; echo $? > {tmp_path}/rrc\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    subprocess.run(["unshare", "-rm", "sh", "-c", script], env=env, timeout=120, check=True)
    err = (tmp_path / "err").read_text().strip()
    assert err == f"hil run: --out: {ro}/run is not writable (see `hil run --help`)", err
    assert int((tmp_path / "rc").read_text()) == health.EXIT_USAGE
    assert (tmp_path / "ls").read_text() == ""  # nothing started: no log, no report
    recorder_err = (tmp_path / "rerr").read_text()
    assert "Traceback" not in recorder_err, recorder_err
    line = recorder_err.strip()
    assert "\n" not in line and line.startswith("hil record: --mcap: ") and str(ro) in line, line
    assert "Read-only file system" in line
    assert int((tmp_path / "rrc").read_text()) == health.EXIT_USAGE


def test_an_mcap_location_that_cannot_be_written_is_refused_before_anything_starts(tmp_path):
    """The launcher checks where the recorder will write (BenchOptions.mcap, or RUN/RUN.mcap)."""
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.raises(RunRefused, match=f"--mcap {blocker}/x.mcap: cannot write there"):
        run_bench(
            BenchOptions(duration=1.0, out=str(tmp_path / "run"), mcap=str(blocker / "x.mcap")),
            log=lambda *_: None,
        )
    assert not (tmp_path / "run" / "plant.log").exists()


def test_an_unwritable_run_directory_is_refused_before_anything_starts(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.raises(RunRefused, match="cannot write the run directory"):
        run_bench(BenchOptions(duration=1.0, out=str(blocker / "run")), log=lambda *_: None)


@needs_namespaces
@pytest.mark.bench
def test_a_full_disk_before_the_start_is_one_line_and_leaves_nothing_behind(tmp_path):
    """A tmpfs filled to the last byte before hil run: one line naming the run directory and
    ENOSPC, exit 2, nothing started, and no probe file left in the run directory."""
    mount = tmp_path / "disk"
    mount.mkdir()
    script = (
        f"mount -t tmpfs -o size=2m tmpfs {mount} && mkdir {mount}/run || exit 99\n"
        f"dd if=/dev/zero of={mount}/filler bs=64k 2>/dev/null\n"
        f"{sys.executable} -m hil.cli run --duration 1 --out {mount}/run --rerun off "
        f"> {tmp_path}/out 2> {tmp_path}/err; echo $? > {tmp_path}/rc\n"
        f"ls -A {mount}/run > {tmp_path}/ls\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    subprocess.run(["unshare", "-rm", "sh", "-c", script], env=env, timeout=120, check=True)
    err = (tmp_path / "err").read_text().strip()
    assert "\n" not in err and err.startswith(f"hil run: cannot write the run directory {mount}/run"), err
    assert "No space left on device" in err
    assert int((tmp_path / "rc").read_text()) == health.EXIT_USAGE
    assert (tmp_path / "ls").read_text() == ""  # no .write-test, no log, no report
