"""Campaigns on a real Dask scheduler with separate `dask worker` processes started here: batches
sized for the cluster's worker threads, the dashboard link printed and drawn (bokeh), a warning
while no worker has joined, and a one-line error for a scheduler that is not there."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest

from hil.studies import campaign
from hil.studies.campaign import expand, load_spec, plan_batches, read_table, run_campaign

SPEC = """
[campaign]
name = "cluster"
metrics = ["rms_error_after_tf_rad", "time_outside_bound_s", "finite"]

[[sweep]]
name = "grid"
scenario = ["iv_b2_fault_c"]
controller = ["fpbsmc", "bsmc"]
observer = [true, false]
seed = [1, 2]
duration_s = 1.6
"""
BIN = Path(sys.executable).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Cluster:
    """A `dask scheduler` on loopback (with its dashboard) and `dask worker` processes, each its own."""

    def __init__(self, tmp_path: Path) -> None:
        self.port, self.dashboard_port = _free_port(), _free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.env = {**os.environ, "NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
        self.log = open(tmp_path / "dask.log", "w")
        self.procs = [self._start(["dask", "scheduler", "--host", "127.0.0.1", "--port", str(self.port),
                                   "--dashboard-address", f"127.0.0.1:{self.dashboard_port}"])]  # fmt: skip

    def _start(self, words: list[str]) -> subprocess.Popen:
        return subprocess.Popen(
            [str(BIN / words[0]), *words[1:]], stdout=self.log, stderr=self.log, env=self.env
        )

    def add_worker(self) -> None:
        self.procs.append(self._start(["dask", "worker", self.address, "--nthreads", "1", "--nworkers", "1",
                                       "--host", "127.0.0.1", "--no-dashboard"]))  # fmt: skip

    def threads(self) -> int:
        from dask.distributed import Client

        with Client(self.address, timeout="20s") as client:
            return sum(w["nthreads"] for w in client.scheduler_info(n_workers=-1)["workers"].values())

    def stop(self) -> None:
        for proc in reversed(self.procs):
            proc.terminate()
        for proc in self.procs:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self.log.close()


@pytest.mark.dask
@pytest.mark.timeout(300)
def test_a_campaign_on_a_scheduler_with_two_worker_processes(tmp_path, monkeypatch):
    """Two `dask worker` processes of one thread each: the batches are sized for their 2 threads,
    not for this machine's CPUs (1 here, as the test makes os.cpu_count say), the dashboard link is
    printed and its page is drawn, and both workers compute."""
    monkeypatch.setattr(campaign.os, "cpu_count", lambda: 1)
    spec_file = tmp_path / "cluster.toml"
    spec_file.write_text(SPEC)
    spec = load_spec(spec_file)
    runs = expand(spec)
    assert len(plan_batches(runs, 0, 2)) != len(plan_batches(runs, 0, 1))  # the sizes tell them apart
    cluster = _Cluster(tmp_path)
    try:
        cluster.add_worker()
        cluster.add_worker()
        deadline = time.monotonic() + 120
        while cluster.threads() < 2:
            assert time.monotonic() < deadline, (tmp_path / "dask.log").read_text()[-2000:]
            time.sleep(0.5)
        lines: list[str] = []
        manifest = run_campaign(
            spec, tmp_path / "out", scheduler=cluster.address, progress=False, log=lines.append
        )
        assert manifest["complete"] and manifest["where"] == cluster.address
        assert manifest["batches"] == len(plan_batches(runs, 0, 2)), lines
        (link,) = [line.split(": ", 1)[1] for line in lines if line.startswith("Dask dashboard: ")]
        assert link.startswith(f"http://127.0.0.1:{cluster.dashboard_port}/")
        page = urllib.request.urlopen(link, timeout=30).read().decode()
        assert "bokeh" in page.lower() and "Dask needs bokeh" not in page
        assert not any(line.startswith("warning") for line in lines)
        pids = {r["worker_pid"] for r in _batches(tmp_path / "out")}
        assert len(pids) == 2  # both worker processes computed batches
        assert len(read_table(tmp_path / "out" / "results.csv")) == len(runs)
    finally:
        cluster.stop()


def _batches(out: Path) -> list[dict]:
    import json

    return [json.loads(p.read_text()) for p in (out / "batches").glob("*.json")]


@pytest.mark.dask
@pytest.mark.timeout(300)
def test_a_scheduler_without_workers_is_reported_and_the_campaign_runs_once_one_joins(tmp_path):
    spec_file = tmp_path / "cluster.toml"
    spec_file.write_text(SPEC)
    spec = load_spec(spec_file)
    cluster = _Cluster(tmp_path)
    lines: list[str] = []
    result: dict = {}
    try:
        deadline = time.monotonic() + 60
        while True:  # the scheduler answers
            try:
                assert cluster.threads() == 0
                break
            except OSError:
                assert time.monotonic() < deadline
                time.sleep(0.5)

        def run() -> None:
            out = tmp_path / "out"
            result["manifest"] = run_campaign(
                spec, out, scheduler=cluster.address, progress=False, log=lines.append
            )

        thread = threading.Thread(target=run, daemon=True)
        thread.start()
        deadline = time.monotonic() + 60
        while not any(line.startswith("warning: no Dask worker") for line in lines):
            assert time.monotonic() < deadline and thread.is_alive(), lines
            time.sleep(0.2)
        (warning,) = [line for line in lines if line.startswith("warning")]
        assert cluster.address in warning and f"dask worker {cluster.address}" in warning
        cluster.add_worker()
        thread.join(240)
        assert not thread.is_alive() and result["manifest"]["complete"], lines
    finally:
        cluster.stop()


@pytest.mark.cli
@pytest.mark.timeout(120)
def test_an_unreachable_scheduler_is_one_clear_line(tmp_path):
    spec_file = tmp_path / "cluster.toml"
    spec_file.write_text(SPEC)
    address = f"tcp://127.0.0.1:{_free_port()}"  # nothing listens there
    result = subprocess.run([str(BIN / "hil"), "campaign", str(spec_file), "--out", str(tmp_path / "out"),
                             "--scheduler", address, "--no-progress"], capture_output=True, text=True,
                            timeout=100)  # fmt: skip
    assert result.returncode == 2, result.stderr
    errors = [line for line in result.stderr.splitlines() if line.strip()]
    assert errors[-1].startswith(f"hil campaign: --scheduler: cannot reach the Dask scheduler at {address}")
    assert "Traceback" not in result.stderr and "cannot write" not in result.stderr
