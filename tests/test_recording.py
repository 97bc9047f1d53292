"""Run logs: one MCAP per run (values read back), live Rerun into a real receiver, replay,
Rerun's own MCAP import, crash recovery after kill -9, and a clean finish on SIGTERM."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rrc
from mcap.reader import make_reader

from hil.bench.launcher import Bench, run_bench
from hil.bench.options import BenchOptions, free_ports
from hil.io.logfiles import recover, replay
from hil.io.protocol import ControlCode, MessageType
from hil.io.telemetry import CLASSES, from_proto

BIN = Path(sys.executable).parent
RERUN = str(BIN / "rerun")


def rrd_series(path: Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """``(sim_time_ns, values)`` of one scalar entity of an .rrd, sorted by time."""
    times, values = [], []
    with warnings.catch_warnings():  # a received stream has no footer: whole-file scan, as intended
        warnings.simplefilter("ignore")
        reader = rrc.RrdReader(path)
    for chunk in reader.stream():
        if chunk.entity_path != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if "Scalars:scalars" not in names:
            continue
        times += batch.column(names.index("sim_time")).cast("int64").to_pylist()
        values += batch.column(names.index("Scalars:scalars")).to_pylist()
    order = np.argsort(times)
    return np.asarray(times)[order], np.asarray(values, dtype=float)[order]


def entities(path: Path) -> set[str]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reader = rrc.RrdReader(path)
    return {chunk.entity_path for chunk in reader.stream()}


def verify(path: Path, footers: bool = True) -> subprocess.CompletedProcess:
    args = [RERUN, "rrd", "verify", str(path)] + ([] if footers else ["--check-footers", "false"])
    return subprocess.run(args, capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    """A 2 s real-time run streamed live into `rerun --serve-grpc --save` on loopback."""
    tmp = tmp_path_factory.mktemp("live")
    port = free_ports(1)[0]
    received = tmp / "received.rrd"
    receiver = subprocess.Popen(
        [RERUN, "--serve-grpc", "--port", str(port), "--bind", "127.0.0.1", "--save", str(received)],
        stdout=subprocess.DEVNULL, stderr=open(tmp / "receiver.log", "w"),
    )  # fmt: skip
    from hil.io.viewer import viewer_listening

    deadline = time.monotonic() + 60  # `--rerun connect` is refused while nothing listens
    while not viewer_listening("127.0.0.1", port) and time.monotonic() < deadline:
        time.sleep(0.1)
    out = tmp / "run"
    summary = run_bench(
        BenchOptions(duration=2.0, out=str(out), rerun=f"connect=rerun+http://127.0.0.1:{port}/proxy"),
        log=lambda *_: None,
    )
    time.sleep(1.0)
    receiver.send_signal(signal.SIGINT)
    receiver.wait(30)
    return {
        "summary": summary,
        "out": out,
        "mcap": out.with_suffix(".mcap"),
        "received": received,
        "tmp": tmp,
    }


@pytest.mark.bench
def test_one_mcap_per_run_with_what_was_sent(live_run):
    summary, mcap = live_run["summary"], live_run["mcap"]
    plant = np.load(live_run["out"] / "plant.npz")
    with open(mcap, "rb") as f:
        reader = make_reader(f)
        info = reader.get_summary()
        topics = {c.topic: c for c in info.channels.values()}
        counts = {c.topic: info.statistics.channel_message_counts[c.id] for c in info.channels.values()}
        schemas = {info.schemas[c.schema_id].name for c in info.channels.values()}
        expected = {f"parafoil_hil.{n}" for n in ("State", "Command", "Delivered", "Timing", "Event")}
        expected |= {"foxglove.FrameTransform", "foxglove.PoseInFrame"}
        assert expected <= schemas
        assert all(c.message_encoding == "protobuf" for c in topics.values())
        links = summary["links"]
        assert counts["/plant/state"] == links["state"]["sent"] == summary["steps"]
        assert counts["/controller/command"] == links["command"]["sent"]
        assert counts["/bridge/delivered"] == links["delivered"]["sent"]
        assert counts["/plant/timing"] == summary["steps"]
        assert counts["/events"] >= 3  # the three segments of fault (c)
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}["run"]
        assert metadata["scenario"] == "demo_realtime" and metadata["controller"] == "fpbsmc"
        assert {"git_revision", "packages", "seed", "parameter_set"} <= metadata.keys()
        assert [a.name for a in reader.iter_attachments()] == ["demo_realtime.toml"]
        # values, not only counts: every state equals what the plant logged for its step
        attitude = {}
        for _, _, message in reader.iter_messages(topics=["/plant/state"]):
            proto = CLASSES["State"]()
            proto.ParseFromString(message.data)
            attitude[proto.step] = from_proto(MessageType.STATE, proto)[0]
            assert message.publish_time == proto.send_time_ns <= message.log_time
        assert sorted(attitude) == list(range(summary["steps"]))
        stacked = np.array([attitude[k] for k in range(summary["steps"])])
        assert np.array_equal(stacked, plant["truth"][:, 0])
        assert info.statistics.message_end_time - info.statistics.message_start_time < 10e9


@pytest.mark.bench
def test_the_mcap_has_the_documented_topics_and_link_counters(live_run):
    """Every topic of the run's MCAP, with its schema, is one of LOG_TOPICS (docs/recording.md's
    table), and each /links message carries its link's counters from the run summary."""
    from hil.io.protocol import LINK_COUNTERS
    from hil.io.telemetry import LOG_TOPICS

    links = {}
    with open(live_run["mcap"], "rb") as f:
        reader = make_reader(f)
        info = reader.get_summary()
        written = {(c.topic, info.schemas[c.schema_id].name) for c in info.channels.values()}
        for _, _, message in reader.iter_messages(topics=["/links"]):
            proto = CLASSES["LinkStats"]()
            proto.ParseFromString(message.data)
            links[proto.link] = proto
    assert written == {(topic, schema) for topic, schema, _, _ in LOG_TOPICS}
    summary = live_run["summary"]["links"]
    assert set(links) == set(summary) and {"state", "command", "delivered"} <= set(links)
    for name, proto in links.items():
        assert {c: getattr(proto, c) for c in LINK_COUNTERS} == {c: summary[name][c] for c in LINK_COUNTERS}
        assert proto.transit_p50_us == ((summary[name]["transit_us"] or {}).get("p50") or 0.0)


@pytest.mark.bench
def test_live_stream_reaches_a_real_receiver(live_run):
    received = live_run["received"]
    result = verify(received, footers=False)  # a received stream has no footer (it was a stream)
    assert result.returncode == 0, result.stdout + result.stderr
    names = entities(received)
    assert {"/attitude/yaw", "/error/yaw", "/torque/yaw", "/disturbance/yaw", "/world/parafoil",
            "/world/substage", "/timing"} <= names  # fmt: skip
    t, v = rrd_series(received, "/attitude/yaw")
    assert v.shape[1] == 2  # measured and reference
    # one sample per 10th step (100 Hz) that reached the recorder complete: its state, command and
    # delivered torque (a state the controller skipped as stale has no command), as in the MCAP
    steps = {}
    for topic, kind in (("/plant/state", "State"), ("/controller/command", "Command"),
                        ("/bridge/delivered", "Delivered")):  # fmt: skip
        steps[topic] = set()
        with open(live_run["mcap"], "rb") as f:
            for _, _, message in make_reader(f).iter_messages(topics=[topic]):
                proto = CLASSES[kind]()
                proto.ParseFromString(message.data)
                steps[topic].add(proto.step)
    complete = {k for k in set.intersection(*steps.values()) if k % 10 == 0}
    assert sorted(t) == sorted(k * 1_000_000 for k in complete)
    # the loop ran: complete steps reached the viewer. How many of the 200 depends on the host: after
    # a stall the controller answers only the newest state, so a loaded machine completes fewer.
    assert complete, "no complete step reached the viewer"


@pytest.mark.bench
def test_replay_gives_the_same_series(live_run):
    out = live_run["tmp"] / "replay.rrd"
    replay(live_run["mcap"], f"save={out}", log=lambda *_: None)
    assert verify(out).returncode == 0
    for entity in ("/attitude/yaw", "/error/yaw", "/torque/yaw"):
        t_live, v_live = rrd_series(live_run["received"], entity)
        t_rep, v_rep = rrd_series(out, entity)
        assert np.array_equal(t_live, t_rep), entity
        assert np.allclose(v_live, v_rep, equal_nan=True, rtol=0, atol=0), entity


@pytest.mark.bench
def test_rerun_mcap_import_shows_the_poses_natively(live_run):
    out = live_run["tmp"] / "converted.rrd"
    result = subprocess.run([RERUN, "mcap", "convert", str(live_run["mcap"]), "-o", str(out)],
                            capture_output=True, text=True, timeout=120)  # fmt: skip
    assert result.returncode == 0, result.stderr
    components = set()
    for chunk in rrc.RrdReader(out).stream():
        if chunk.entity_path in ("/tf", "/parafoil/pose", "/substage/pose"):
            components |= set(chunk.to_record_batch().schema.names)
    assert any("Transform3D" in c for c in components), components
    assert any("translation" in c.lower() for c in components), components


@pytest.mark.bench
def test_kill_9_of_the_recorder_then_recover(tmp_path):
    bench = Bench(BenchOptions(duration=3.0, out=str(tmp_path / "run"), rerun="off"))
    bench.start()
    bench.control(ControlCode.START)
    time.sleep(2.0)
    killed_ns = time.time_ns()
    bench.procs["recorder"].kill()
    bench.wait()
    bench.collect()
    mcap = bench.mcap_path
    with pytest.raises(Exception):  # noqa: B017  (the cut-off file has no summary)
        with open(mcap, "rb") as f:
            make_reader(f).get_summary().statistics.message_count  # noqa: B018
    report = recover(mcap, log=lambda *_: None)
    assert not report["was_finished"]
    assert killed_ns - report["last_log_time_ns"] < 1.0e9  # lost at most about one second
    with open(report["output"], "rb") as f:
        reader = make_reader(f)
        steps = []
        for _, _, message in reader.iter_messages(topics=["/plant/state"]):
            proto = CLASSES["State"]()
            proto.ParseFromString(message.data)
            steps.append(proto.step)
    assert steps == list(range(len(steps))) and len(steps) > 1000  # everything up to the cut, in order


@pytest.mark.bench
@pytest.mark.cli
def test_sigterm_finishes_the_file(tmp_path):
    out = tmp_path / "run"
    command = [str(BIN / "hil"), "run", "--duration", "30", "--out", str(out), "--rerun", "off"]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (out / "plant.stderr").exists() or "control START" not in _read(out / "plant.log"):
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.2)
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    proc.wait(60)
    with open(out.with_suffix(".mcap"), "rb") as f:
        info = make_reader(f).get_summary()
    assert info.statistics.message_count > 1000
    import json

    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] == "SIGTERM"
    assert summary["steps"] < 30000


def _read(path: Path) -> str:
    return path.read_text() if path.exists() else ""


@pytest.mark.bench
def test_a_full_disk_is_a_clear_error_and_does_not_stop_the_loop(tmp_path):
    """/dev/full fails every write with ENOSPC, as a full disk does: the recorder's failure is a
    log write failure (a degraded verdict that names it), the run itself completes."""
    options = BenchOptions(duration=1.5, out=str(tmp_path / "run"), rerun="off", mcap="/dev/full")
    returned = run_bench(options, log=lambda *_: None)
    import json

    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["verdict"] == returned["verdict"] == "degraded"
    assert any("recorder" in r and "No space left on device" in r for r in summary["verdict_reasons"])
    assert summary["steps"] == 1500 and summary["links"]["state"]["received"] == 1500


def test_an_unwritable_run_directory_is_a_clear_error(tmp_path):
    from hil.bench.options import BenchError

    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.raises(BenchError, match="cannot write the run directory"):
        run_bench(BenchOptions(duration=1.0, out=str(blocker / "run")), log=lambda *_: None)
