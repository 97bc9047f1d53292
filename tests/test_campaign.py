"""`hil campaign`: specs, the Dask runs, the table, resume and errors."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.config.loading import ConfigError
from hil.sim.batch import BatchSimulator, simulate_case
from hil.sim.metrics import compute_metrics
from hil.studies.campaign import (
    AXES,
    CampaignInterrupted,
    expand,
    load_spec,
    plan_batches,
    read_table,
    run_campaign,
)

SMALL = """
[campaign]
name = "small"
metrics = ["rms_error_after_tf_rad", "peak_error_after_onset_rad", "time_outside_bound_s", "breach_steps",
           "settling_time_s", "finite", "fault_estimate_relative_error"]
batch_size = 4

[faults.soft]
segments = [{ start_s = 0.2, efficiency = 0.7, bias_amplitude_Nm = 3e4, bias_frequency_rad_s = 1.0 }]

[[sweep]]
name = "grid"
scenario = ["iv_b2_fault_c", "iv_b2_fault_d"]
controller = ["fpbsmc", "bsmc"]
observer = [true, false]
seed = [1, 2]
duration_s = 1.6

[[sweep]]
name = "robust"
scenario = ["iv_b2_fault_c"]
controller = ["fpbsmc", "pbc"]
fault = ["soft", "none"]
fault_scale = [0.5, 2.0]
delay_ms = [0.0, 3.0]
jitter_ms = [1.0]
inertia_scale = [0.8]
seed = { first = 4, count = 1 }
duration_s = 1.6
"""
SMALL_RUNS = 2 * 2 * 2 * 2 + 2 * 2 * 2 * 2


def _spec_file(tmp_path: Path, text: str = SMALL, name: str = "small.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _same(a, b) -> bool:
    if isinstance(b, float) and a is not None:
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-15)
    return a == b


@pytest.mark.dask
def test_small_campaign_on_a_local_cluster_gives_the_single_run_values(tmp_path):
    spec = load_spec(_spec_file(tmp_path))
    out = tmp_path / "out"
    manifest = run_campaign(spec, out, workers=2, progress=False, log=lambda *_: None)
    assert manifest["complete"] and manifest["batches_computed"] == manifest["batches"] == 8
    assert manifest["where"].startswith("LocalCluster, 2 worker")
    rows = read_table(out / "results.csv")
    assert len(rows) == SMALL_RUNS
    columns = ["sweep", "run_id", *[a if a != "observer" else "smdo" for a in AXES], *spec.campaign.metrics]
    assert sorted(rows[0]) == sorted([*columns, "keeps_bound"])
    workers = {json.loads(p.read_text())["worker_pid"] for p in (out / "batches").glob("*.json")}
    assert len(workers) == 2  # both workers ran batches
    # every row equals the scalar in-process run of its case
    runs = expand(spec)
    assert [r["run_id"] for r in rows] == [r.run_id for r in runs]
    for row, run in zip(rows, runs, strict=True):
        assert row["controller"] == run.case.controller and row["smdo"] == run.case.observer
        expected = compute_metrics(run.case.scenario, simulate_case(run.case))
        for name in spec.campaign.metrics:
            assert _same(row[name], expected[name]), (row["run_id"], name, row[name], expected[name])
        assert row["keeps_bound"] == (expected["finite"] and expected["time_outside_bound_s"] == 0.0)
    # the axes reached the cases: fault scale, inertia and delay differ between rows
    robust = [r for r in runs if r.sweep == "robust"]
    soft = [r for r in robust if r.values["fault"] == "soft"]
    assert sorted({r.case.scenario.faults[0].efficiency for r in soft}) == pytest.approx([0.4, 0.85])
    assert {r.case.scenario.plant.controller_inertia_scale for r in robust} == {0.8}
    assert all(r.case.scenario.faults == [] for r in robust if r.values["fault"] == "none")
    assert len({r["rms_error_after_tf_rad"] for r in rows}) > SMALL_RUNS // 2
    report = (out / "report.md").read_text()
    assert "Sweep `grid`" in report and "Sweep `robust`" in report
    assert "against command delay (ms)" in report and (out / "robust_fault_delay.png").exists()


@pytest.mark.dask
def test_interrupted_campaign_resumes_without_redoing_finished_batches(tmp_path):
    spec = load_spec(_spec_file(tmp_path))
    out = tmp_path / "out"
    with pytest.raises(CampaignInterrupted):
        run_campaign(spec, out, workers=1, progress=False, stop_after_batches=3, log=lambda *_: None)
    first = json.loads((out / "campaign.json").read_text())
    assert not first["complete"] and first["batches_computed"] == 3
    files = {p.name: p.stat().st_mtime_ns for p in (out / "batches").glob("*.json")}
    assert len(files) == 3 and not (out / "results.csv").exists()
    second = run_campaign(spec, out, workers=1, progress=False, log=lambda *_: None)
    assert second["complete"] and second["batches_reused"] == 3 and second["batches_computed"] == 5
    assert set(second["computed_ids"]).isdisjoint(first["computed_ids"])
    assert set(second["computed_ids"]) | set(first["computed_ids"]) == {b.batch_id for b in plan_batches(
        expand(spec), 4, 1)}  # fmt: skip
    for name, mtime in files.items():  # the finished batches were not rewritten
        assert (out / "batches" / name).stat().st_mtime_ns == mtime
    rows = read_table(out / "results.csv")
    assert len(rows) == SMALL_RUNS
    # a third run finds everything done and computes nothing
    third = run_campaign(spec, out, workers=1, progress=False, log=lambda *_: None)
    assert third["batches_computed"] == 0 and read_table(out / "results.csv") == rows


HEAD = "[campaign]\nname = 'x'\n"
SWEEP = "[[sweep]]\nname = 'a'\nscenario = ['iv_b2_fault_c']\n"
BAD_SPECS = [
    (HEAD + "bogus = 1\n" + SWEEP, "campaign.bogus", "unknown key"),
    (HEAD + "[[sweep]]\nname = 'a'\nscenario = ['no_such_scenario']\n", "sweep.0.scenario.0", "cannot load"),
    (HEAD + SWEEP + "controller = ['lqr']\n", "sweep.0.controller.0", "fpbsmc"),
    (HEAD + SWEEP + "fault = ['huge']\n", "sweep.0.fault.0", "unknown fault set"),
    (HEAD + SWEEP + "inertia_scale = [0.0]\n", "sweep.0.inertia_scale.0", "greater than 0"),
    (HEAD + "metrics = ['speed']\n" + SWEEP, "campaign.metrics.0", "rms_error_after_tf_rad"),
    (HEAD + SWEEP + SWEEP, "sweep.1.name", "used twice"),
    (
        HEAD + SWEEP + "[sweep.set]\n'gains.fpbsmc.lambda' = [1.0]\n",
        "sweep.0.set.gains.fpbsmc.lambda.0",
        "scenario field 'gains.fpbsmc.lambda': unknown key",
    ),
    (
        HEAD + SWEEP + "[sweep.set]\n'servo.bandwidth_hz' = [40.0, -1.0]\n",
        "sweep.0.set.servo.bandwidth_hz.1",
        "greater than 0",
    ),
    (HEAD + SWEEP + "[sweep.set]\n'scenario.seed' = [3]\n", "sweep.0.set.scenario.seed", "own axes"),
    (
        HEAD + SWEEP + "[sweep.set]\n'gains.fpbsmc.alpha2' = [0.5]\n",
        "sweep.0.set.gains.fpbsmc.alpha2.0",
        "(52)",
    ),
    (HEAD + SWEEP + "netem = ['', 'lose 3%']\n", "sweep.0.netem.1", "unknown word 'lose'"),
    (HEAD + SWEEP + "delay_ms = [0.0, 2.0]\nnetem = ['delay 3ms']\n", "sweep.0.netem.0", "delay of its own"),
    (HEAD + SWEEP + "netem = ['steps 2']\n", "sweep.0.netem.0", "actuation_delay_steps"),
    (HEAD + SWEEP + "seed = { first = 1 }\n", "sweep.0.seed", ""),
    (HEAD, "sweep", "required field is missing"),
    ("[campaign\n", "<syntax>", "not valid TOML"),
]


@pytest.mark.parametrize(("text", "field", "reason"), BAD_SPECS)
def test_a_bad_spec_names_the_file_the_field_and_the_reason(tmp_path, text, field, reason):
    path = _spec_file(tmp_path, text, "bad.toml")
    with pytest.raises(ConfigError) as info:
        load_spec(path)
    assert info.value.path == str(path)
    assert info.value.field.startswith(field), info.value
    assert reason in info.value.reason


SETTINGS = """
[campaign]
name = "settings"
metrics = ["rms_error_after_tf_rad", "time_outside_bound_s", "finite"]
[[sweep]]
name = "servo_and_gain"
scenario = ["iv_b2_fault_c"]
controller = ["fpbsmc"]
seed = [1]
duration_s = 1.6
[sweep.set]
"servo.bandwidth_hz" = [20.0, 40.0]
"gains.fpbsmc.lambda_" = [40.0, 60.0]
"""


NETEM = """
[campaign]
name = "link"
metrics = ["rms_error_after_tf_rad", "time_outside_bound_s", "finite"]
[[sweep]]
name = "lossy"
scenario = ["iv_b2_fault_c"]
controller = ["fpbsmc", "smc"]
delay_ms = [2.0]
netem = ["", "loss 10% 25%", "duplicate 5% reorder 20% gap 2"]
seed = [3]
duration_s = 1.6
"""


@pytest.mark.dask
def test_a_sweep_impairs_the_command_link_with_any_netem_options(tmp_path):
    spec = load_spec(_spec_file(tmp_path, NETEM, "link.toml"))
    runs = expand(spec)
    assert [r.case.link_text for r in runs[:3]] == [
        "delay 2.0ms", "delay 2.0ms loss 10% 25%", "delay 2.0ms duplicate 5% reorder 20% gap 2"]  # fmt: skip
    manifest = run_campaign(spec, tmp_path / "out", workers=1, progress=False, log=lambda *_: None)
    assert manifest["complete"]
    rows = read_table(tmp_path / "out" / "results.csv")
    assert [r["netem"] for r in rows[:3]] == ["none", "loss 10% 25%", "duplicate 5% reorder 20% gap 2"]
    for row, run in zip(rows, runs, strict=True):
        expected = compute_metrics(run.case.scenario, simulate_case(run.case))
        assert _same(row["rms_error_after_tf_rad"], expected["rms_error_after_tf_rad"])
    assert len({r["rms_error_after_tf_rad"] for r in rows}) == 6
    report = (tmp_path / "out" / "report.md").read_text()
    assert "against command link netem options" in report and "`loss 10% 25%`" in report
    assert (tmp_path / "out" / "lossy_netem.png").exists()


@pytest.mark.dask
def test_a_sweep_sets_any_scenario_field(tmp_path):
    """`[sweep.set]`: dotted scenario fields as axes; a missing [servo] table is created."""
    spec = load_spec(_spec_file(tmp_path, SETTINGS, "settings.toml"))
    runs = expand(spec)
    assert len(runs) == 4
    assert [(r.case.scenario.servo.bandwidth_hz, r.case.scenario.gains.fpbsmc.lambda_) for r in runs] == [
        (20.0, 40.0), (20.0, 60.0), (40.0, 40.0), (40.0, 60.0)]  # fmt: skip
    manifest = run_campaign(spec, tmp_path / "out", workers=1, progress=False, log=lambda *_: None)
    assert manifest["complete"]
    rows = read_table(tmp_path / "out" / "results.csv")
    for row, run in zip(rows, runs, strict=True):
        assert row["servo.bandwidth_hz"] == run.values["servo.bandwidth_hz"]
        expected = compute_metrics(run.case.scenario, simulate_case(run.case))
        assert _same(row["rms_error_after_tf_rad"], expected["rms_error_after_tf_rad"])
    assert len({r["rms_error_after_tf_rad"] for r in rows}) == 4
    assert "against `servo.bandwidth_hz`" in (tmp_path / "out" / "report.md").read_text()


@pytest.mark.cli
def test_cli_reports_a_bad_spec_and_exits_2(tmp_path):
    path = _spec_file(tmp_path, BAD_SPECS[0][0], "bad.toml")
    out = subprocess.run(
        [sys.executable, "-m", "hil.cli", "campaign", str(path), "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2
    assert str(path) in out.stderr and "campaign.bogus" in out.stderr and "unknown key" in out.stderr


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for(predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return False


INTERRUPTIBLE = """
[campaign]
name = "slow"
batch_size = 1
[[sweep]]
name = "nine_dof"
scenario = ["iv_b2_nine_dof_fault_c"]
controller = ["fpbsmc", "bsmc"]
seed = { first = 1, count = 15 }
duration_s = 8.0
"""


@pytest.mark.dask
@pytest.mark.cli
@pytest.mark.timeout(900)  # its own waits add up to 480 s
def test_ctrl_c_stops_the_cli_and_the_same_command_resumes(tmp_path):
    """A real SIGINT to the whole process group (as a terminal sends it), then the same command."""
    spec = _spec_file(tmp_path, INTERRUPTIBLE, "slow.toml")
    out = tmp_path / "out"
    command = [sys.executable, "-m", "hil.cli", "campaign", str(spec), "--out", str(out), "--workers", "1",
               "--no-progress"]  # fmt: skip
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)  # fmt: skip
    try:
        assert _wait_for(lambda: any((out / "batches").glob("*.json")), 120), "no batch finished"
        os.killpg(proc.pid, signal.SIGINT)
        output, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, output
    assert "interrupted" in output and "run the same command again to resume" in output
    done = {p.name for p in (out / "batches").glob("*.json")}
    assert 0 < len(done) < 30, done
    second = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stdout + second.stderr
    manifest = json.loads((out / "campaign.json").read_text())
    assert manifest["batches_reused"] == len(done) and manifest["batches_computed"] == 30 - len(done)
    assert len(read_table(out / "results.csv")) == 30


@pytest.mark.dask
@pytest.mark.cli
@pytest.mark.timeout(900)  # its own waits add up to 420 s
def test_a_worker_killed_mid_campaign_loses_nothing(tmp_path):
    """SIGKILL to a real LocalCluster worker process as soon as it has finished a batch (it has
    taken the next one): Dask gives that batch to a worker again (the nanny restarts the dead
    one), the campaign completes, and every row equals the batch simulator run in-process."""
    text = INTERRUPTIBLE.replace("count = 15", "count = 6").replace("duration_s = 8.0", "duration_s = 30.0")
    spec_path = _spec_file(tmp_path, text, "slow.toml")
    out = tmp_path / "out"
    command = [sys.executable, "-m", "hil.cli", "campaign", str(spec_path), "--out", str(out),
               "--workers", "2", "--no-progress"]  # fmt: skip
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)  # fmt: skip
    try:
        assert _wait_for(lambda: any((out / "batches").glob("*.json")), 120), "no batch finished"
        first = next((out / "batches").glob("*.json"))
        victim = json.loads(first.read_text())["worker_pid"]
        os.kill(victim, signal.SIGKILL)
        output, _ = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, output
    manifest = json.loads((out / "campaign.json").read_text())
    assert manifest["complete"] and not manifest.get("failed")
    assert manifest["workers_lost"] == [victim]  # and it says so
    assert f"1 worker(s) died or left during the campaign (pid {victim})" in output
    rows = read_table(out / "results.csv")
    assert len(rows) == 12
    spec = load_spec(spec_path)
    runs = expand(spec)
    expected = BatchSimulator([r.case for r in runs]).run().metrics
    for row, metrics in zip(rows, expected, strict=True):
        assert _same(row["rms_error_after_tf_rad"], metrics["rms_error_after_tf_rad"]), row["run_id"]
        assert row["keeps_bound"] == (metrics["finite"] and metrics["time_outside_bound_s"] == 0.0)


@pytest.mark.dask
def test_campaign_on_an_existing_dask_cluster(tmp_path):
    """`--scheduler`: a scheduler and a worker started here, on loopback, as docs/campaigns.md says."""
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "NUMBA_NUM_THREADS": "1"}
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "env": env}
    loopback = ["--host", "127.0.0.1", "--no-dashboard"]
    scheduler = subprocess.Popen(
        [sys.executable, "-m", "distributed.cli.dask_scheduler", "--port", str(port), *loopback], **quiet
    )
    worker = subprocess.Popen(
        [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1", "--nworkers", "1",
         *loopback], **quiet,
    )  # fmt: skip
    try:
        spec = load_spec(_spec_file(tmp_path))
        manifest = run_campaign(
            spec, tmp_path / "out", scheduler=address, progress=False, log=lambda *_: None
        )
        assert manifest["complete"] and manifest["where"] == address
        remote = read_table(tmp_path / "out" / "results.csv")
        local = run_campaign(spec, tmp_path / "local", workers=1, progress=False, log=lambda *_: None)
        assert local["complete"]
        assert remote == read_table(tmp_path / "local" / "results.csv")
    finally:
        for proc in (worker, scheduler):
            proc.terminate()
        for proc in (worker, scheduler):
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()


REPOSITORY_REPORT = Path(__file__).resolve().parent.parent / "docs" / "campaigns" / "iv_b2_comparison"


def test_repository_campaign_spec_covers_the_paper_comparison():
    spec = load_spec("iv_b2_comparison")
    runs = expand(spec)
    comparison = [r for r in runs if r.sweep == "comparison"]
    assert len(comparison) == 4 * 4 * 2 * 20
    assert {r.values["scenario"] for r in comparison} == {f"iv_b2_fault_{f}" for f in "abcd"}
    assert {r.values["controller"] for r in comparison} == {"fpbsmc", "smc", "bsmc", "pbc"}
    assert {r.values["smdo"] for r in comparison} == {True, False}
    assert len({r.values["seed"] for r in comparison}) == 20
    inertia = {r.case.scenario.plant.controller_inertia_scale for r in runs if r.sweep == "inertia_mismatch"}
    assert min(inertia) == pytest.approx(0.7) and max(inertia) == pytest.approx(1.3)
    loss = [r for r in runs if r.sweep == "command_loss"]
    assert len(loss) == 4 * 10 * 5 and {r.case.netem for r in loss} >= {"", "loss 10%", "loss gemodel 2% 5%"}


@pytest.mark.dask
@pytest.mark.timeout(1200)  # 2640 runs: about a minute, several on a loaded host
def test_repository_campaign_reproduces_its_committed_report(tmp_path):
    """The whole campaign (2640 runs, ~30 s on 2 workers) against docs/campaigns/iv_b2_comparison."""
    spec = load_spec("iv_b2_comparison")
    manifest = run_campaign(spec, tmp_path, workers=2, progress=False, log=lambda *_: None)
    assert manifest["complete"]
    rows = read_table(tmp_path / "results.csv")
    committed = read_table(REPOSITORY_REPORT / "results.csv")

    def point(row):  # the grid point (run ids also hash the code's data classes)
        return tuple(row[a if a != "observer" else "smdo"] for a in ("sweep", *AXES))

    assert [point(r) for r in rows] == [point(r) for r in committed]
    for row, old in zip(rows, committed, strict=True):
        assert row["keeps_bound"] == old["keeps_bound"], row["run_id"]
        if old["keeps_bound"]:  # diverged runs may differ in their digits on other hardware
            for name in spec.campaign.metrics:
                assert _same_loose(row[name], old[name]), (row["run_id"], name)


def _same_loose(a, b) -> bool:
    if isinstance(b, float) and isinstance(a, float):
        return math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-12)
    return a == b


@pytest.mark.dask
def test_a_failing_batch_is_reported_and_the_rest_is_kept(tmp_path, monkeypatch):
    """A batch that raises on its worker: the others are written, the campaign says which failed
    (exit 1 from the CLI), and the next run computes only that batch."""
    from dask.distributed import LocalCluster

    import hil.studies.campaign as campaign

    original = campaign.run_batch_task

    def doomed(cases):
        return any(c.controller == "bsmc" and c.scenario.scenario.seed == 2 for c in cases)

    def flaky(cases):
        if doomed(cases):
            raise RuntimeError("injected failure")
        return original(cases)

    spec = load_spec(_spec_file(tmp_path))
    failing = sum(doomed([r.case for r in b.runs]) for b in plan_batches(expand(spec), 4, 1))
    assert 0 < failing < 8
    out = tmp_path / "out"
    # a worker thread in this process (inproc transport, no socket), so that it runs the patched task
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        monkeypatch.setattr(campaign, "run_batch_task", flaky)
        with pytest.raises(campaign.CampaignFailed, match=f"{failing} of 8 batches failed"):
            run_campaign(spec, out, scheduler=cluster.scheduler_address, progress=False, log=lambda *_: None)
    manifest = json.loads((out / "campaign.json").read_text())
    assert len(manifest["failed"]) == failing
    assert all("injected failure" in reason for reason in manifest["failed"].values())
    assert len(list((out / "batches").glob("*.json"))) == 8 - failing and not (out / "results.csv").exists()
    monkeypatch.setattr(campaign, "run_batch_task", original)
    again = run_campaign(spec, out, workers=1, progress=False, log=lambda *_: None)
    assert (
        again["complete"] and again["batches_reused"] == 8 - failing and again["batches_computed"] == failing
    )
    assert set(again["computed_ids"]) == set(manifest["failed"])


@pytest.mark.cli
def test_dry_run_prints_the_plan_and_runs_nothing(tmp_path):
    path = _spec_file(tmp_path)
    out = subprocess.run(
        [sys.executable, "-m", "hil.cli", "campaign", str(path), "--out", str(tmp_path / "o"), "--dry-run"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert f"{SMALL_RUNS} runs, 8 batches, 0 already done" in out.stdout
    assert "sweep grid: 16 runs, 25.6 simulated s, plant second_order" in out.stdout
    assert not (tmp_path / "o" / "batches").exists()


def test_every_scenario_campaign_and_claim_map_in_the_tree_loads():
    """Every shipped and example scenario, campaign and claim map loads (the checks on ``[actuator]``
    and on claim-map axes refuse none of them), and a scenario moves between every actuation."""
    from hil.config.loading import PACKAGE_DIR
    from hil.config.scenario import load_scenario
    from hil.studies.campaign import load_spec
    from hil.studies.claim_map import load_claim_map

    root = PACKAGE_DIR.parent
    scenarios = [p for p in (PACKAGE_DIR / "scenarios").glob("*.toml") if not p.stem.startswith("_")]
    scenarios += list((root / "examples").glob("*/scenario.toml"))
    assert len(scenarios) >= 12
    for path in scenarios:
        scenario = load_scenario(path)
        for kind in ("limited", "brakes", "ideal", "limited"):
            scenario = scenario.with_actuation(kind)
            assert scenario.actuator.kind == kind
            assert kind == "limited" or scenario.actuator.torque_limit_Nm is None
    campaigns = list((PACKAGE_DIR / "campaigns").glob("*.toml")) + list(
        (root / "examples").glob("*/campaign.toml")
    )
    maps = 0
    for path in campaigns:
        if "[claim_map]" in path.read_text():
            load_claim_map(path)
            maps += 1
        else:
            load_spec(path)
    assert maps == 2 and len(campaigns) >= 4


def test_a_law_named_by_file_is_labelled_as_the_user_named_it(tmp_path):
    """``sub/laws.py:Class`` in a campaign: its rows say ``sub/laws.py:Class`` (an absolute path
    given says ``laws.py:Class``), never the machine's directories; the case still names the law
    found from the campaign's directory."""
    import shutil

    from hil.studies.campaign import law_label

    (tmp_path / "sub").mkdir()
    law = tmp_path / "sub" / "laws.py"
    shutil.copy(Path(__file__).with_name("user_laws.py"), law)
    given = ["sub/laws.py:PaperFpbsmc", f"{law}:PaperFpbsmc"]
    text = (
        '[campaign]\nname = "labels"\n\n[[sweep]]\nname = "s"\nscenario = ["iv_b1_no_faults"]\n'
        f"controller = {json.dumps(given)}\nobserver = [false]\nduration_s = 0.05\n"
    )
    runs = expand(load_spec(_spec_file(tmp_path, text)))
    assert [r.values["controller"] for r in runs] == ["sub/laws.py:PaperFpbsmc", "laws.py:PaperFpbsmc"]
    assert all(str(tmp_path) not in json.dumps(r.values) for r in runs)
    # the cases name the file itself (load_spec imported the law from it to check it)
    assert [r.case.controller for r in runs] == [f"{law.resolve()}:PaperFpbsmc", f"{law}:PaperFpbsmc"]
    assert law_label("fpbsmc") == "fpbsmc" and law_label("pkg.module:Law") == "pkg.module:Law"
