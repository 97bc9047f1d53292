"""Run logs: one MCAP per run (values read back), live Rerun into a real receiver, replay,
Rerun's own MCAP import, crash recovery after kill -9, and a clean finish on SIGTERM."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rrc
from host_load import EXIT_S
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
    receiver.wait(EXIT_S)
    return {
        "summary": summary,
        "out": out,
        "mcap": out / "run.mcap",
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


def _mcap_steps(mcap: Path) -> dict[str, set[int]]:
    """The steps of each wire stream in a run's MCAP."""
    steps: dict[str, set[int]] = {}
    for topic, kind in (("/plant/state", "State"), ("/controller/command", "Command"),
                        ("/bridge/delivered", "Delivered")):  # fmt: skip
        steps[topic] = set()
        with open(mcap, "rb") as f:
            for _, _, message in make_reader(f).iter_messages(topics=[topic]):
                proto = CLASSES[kind]()
                proto.ParseFromString(message.data)
                steps[topic].add(proto.step)
    return steps


def _rows(path: Path, entity: str) -> int:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return sum(
            c.num_rows for c in rrc.RrdReader(path).stream() if c.entity_path == entity and not c.is_static
        )


@pytest.mark.bench
def test_live_stream_reaches_a_real_receiver(live_run):
    """Each stream is plotted as it arrives (every 10th step of it at 100 Hz), whether or not the
    other streams of that step arrived; only the joined series wait for their halves. Poses at
    50 Hz, and the events as a text log."""
    received = live_run["received"]
    result = verify(received, footers=False)  # a received stream has no footer (it was a stream)
    assert result.returncode == 0, result.stdout + result.stderr
    names = entities(received)
    assert {"/attitude/yaw/measured", "/attitude/yaw/reference", "/error/yaw/e", "/error/yaw/bound",
            "/torque/yaw/commanded", "/torque/yaw/delivered", "/disturbance/yaw/true",
            "/disturbance/yaw/estimate", "/faults/yaw/eta", "/faults/yaw/bias", "/world/parafoil",
            "/world/substage", "/timing", "/links/state", "/events"} <= names  # fmt: skip
    steps = _mcap_steps(live_run["mcap"])
    state, command, delivered = (
        steps[t] for t in ("/plant/state", "/controller/command", "/bridge/delivered")
    )
    plotted = {
        "/attitude/yaw/measured": state,
        "/attitude/yaw/reference": command,
        "/torque/yaw/commanded": command,
        "/torque/yaw/delivered": delivered,
        "/faults/yaw/eta": delivered,
        "/error/yaw/e": state & command,
        "/disturbance/yaw/true": state & command & delivered,
    }
    for entity, arrived in plotted.items():
        t, v = rrd_series(received, entity)
        assert sorted(t) == sorted(k * 1_000_000 for k in arrived if k % 10 == 0), entity
        assert v.shape == (len(t),) or v.shape[1:] in ((), (1,)), entity
    assert len(rrd_series(received, "/attitude/yaw/measured")[0]) == live_run["summary"]["steps"] // 10
    t, v = rrd_series(received, "/error/yaw/bound")
    assert v.shape[1] == 2 and np.allclose(v[:, 0], -v[:, 1], equal_nan=True)  # +F and -F
    # the 3-D view gets a pose per 20th state (50 Hz), not per 200th
    assert _rows(received, "/world/parafoil") == len([k for k in state if k % 20 == 0])
    # the fault segments of the scenario (three in fault (c)) and the processes' events
    assert _rows(received, "/events") >= 3


@pytest.mark.bench
def test_replay_gives_the_same_series(live_run):
    out = live_run["tmp"] / "replay.rrd"
    result = replay(live_run["mcap"], f"save={out}", log=lambda *_: None)
    assert verify(out).returncode == 0
    for entity in ("/attitude/yaw/measured", "/error/yaw/e", "/torque/yaw/commanded", "/faults/yaw/bias"):
        t_live, v_live = rrd_series(live_run["received"], entity)
        t_rep, v_rep = rrd_series(out, entity)
        assert np.array_equal(t_live, t_rep), entity
        assert np.allclose(v_live, v_rep, equal_nan=True, rtol=0, atol=0), entity
    assert _rows(out, "/events") == _rows(live_run["received"], "/events")
    # a recording of its own: opened beside the live one, it is not merged into it
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        (live,) = rrc.RrdReader(live_run["received"]).recordings()
        (replayed,) = rrc.RrdReader(out).recordings()
    assert replayed.recording_id == result["recording_id"] != live.recording_id
    assert replayed.application_id == live.application_id == "parafoil-hil"


def _listening(port: int) -> set[str]:
    """The local addresses (IPv4, hex as /proc/net/tcp has them) listening on ``port``."""
    found = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        address, _, hex_port = local.partition(":")
        if state == "0A" and int(hex_port, 16) == port:
            found.add(address)
    return found


@pytest.mark.bench
@pytest.mark.cli
@pytest.mark.timeout(180)
def test_serve_web_keeps_serving_the_replay_after_it_ends(live_run, tmp_path):
    """`hil replay --serve-web`: the full URL with ?url=, both servers on 127.0.0.1 only, and a
    client that connects after the replay has ended still receives all of it, until Ctrl-C."""
    from urllib.parse import parse_qs, urlparse

    proc = subprocess.Popen([str(BIN / "hil"), "replay", str(live_run["mcap"]), "--serve-web"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip
    client = None
    try:
        lines = []
        while not lines or not lines[-1].startswith("serving on"):
            line = proc.stdout.readline()
            assert line, "".join(lines)
            lines.append(line)
        url = lines[-1].split()[2].rstrip(";")
        parsed = urlparse(url)
        grpc = parse_qs(parsed.query)["url"][0]
        assert parsed.hostname == "127.0.0.1" and grpc.startswith("rerun+http://127.0.0.1:")
        grpc_port = int(urlparse(grpc.replace("rerun+http", "http")).port)
        assert _listening(parsed.port) == {"0100007F"} and _listening(grpc_port) == {"0100007F"}
        time.sleep(1.0)  # the replay is over: only the server holds the data now
        saved = tmp_path / "late.rrd"
        client = subprocess.Popen([RERUN, grpc, "--save", str(saved), "--port", str(free_ports(1)[0]),
                                   "--bind", "127.0.0.1"], stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL)  # fmt: skip
        expected = _rows(live_run["received"], "/attitude/yaw/measured")
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            time.sleep(1.0)
            if saved.exists() and saved.stat().st_size and _rows(saved, "/attitude/yaw/measured") == expected:
                break
        assert _rows(saved, "/attitude/yaw/measured") == expected
        assert proc.poll() is None  # still serving
    finally:
        if client is not None:
            client.send_signal(signal.SIGINT)
            client.wait(EXIT_S)
        proc.send_signal(signal.SIGINT)
        proc.wait(EXIT_S)
    assert proc.returncode == 0
    time.sleep(0.5)
    assert not _listening(parsed.port) and not _listening(grpc_port)  # Ctrl-C stopped the servers


def _views(container) -> list:
    views = []
    for item in getattr(container, "contents", []):
        views += _views(item) if hasattr(item, "contents") and not hasattr(item, "origin") else [item]
    return views


def test_the_blueprint_and_the_shipped_files(tmp_path):
    """The blueprint opens on sim_time, with eta and the bias in plots of their own (eta on a
    fixed 0..1 axis); docs/rerun/*.rbl are what hil.io.viewer writes, for the application ids a
    run and Rerun's MCAP import (given --application-id parafoil-hil-mcap) carry."""
    from hil.io import viewer

    bp = viewer.blueprint(("yaw",))
    assert str(bp.time_panel.timeline) == "sim_time"
    origins = {str(v.origin): v for v in _views(bp.root_container)}
    assert {"/faults/yaw/eta", "/faults/yaw/bias", "/events", "/torque/yaw"} <= origins.keys()
    assert "/faults" not in origins and type(origins["/events"]).__name__ == "TextLogView"
    written = viewer.save_blueprints(tmp_path)
    assert {p.name for p in written} == {p.name for p in viewer.BLUEPRINT_DIR.glob("*.rbl")}
    for path in written:
        shipped = viewer.BLUEPRINT_DIR / path.name
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            (store,) = rrc.RrdReader(shipped).blueprints()
        wanted = viewer.MCAP_APPLICATION_ID if "mcap" in path.name else viewer.APPLICATION_ID
        assert store.kind == "blueprint" and store.application_id == wanted, path.name
        # the same blueprint (its ids are fresh each time, so the bytes differ a little)
        assert abs(shipped.stat().st_size - path.stat().st_size) < 0.02 * path.stat().st_size, path.name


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
    with open(out / "run.mcap", "rb") as f:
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


@pytest.mark.bench
@pytest.mark.timeout(120)
def test_a_served_web_viewer_dies_with_the_command_that_started_it(tmp_path):
    """`hil replay --serve-web` or `hil run --rerun serve-web` killed by a signal (SIGTERM, or
    SIGKILL, which runs no handler): its `rerun --serve-web` server must not stay behind, holding
    127.0.0.1:9876, where the next run's `--rerun auto` would stream into it."""
    script = tmp_path / "serve.py"
    script.write_text(
        "import sys, time\n"
        "from hil.bench.options import free_ports\n"
        "from hil.io.viewer import WebViewer\n"
        "grpc, web = free_ports(2)\n"
        "viewer = WebViewer.start(host='127.0.0.1', grpc_port=grpc, web_port=web)\n"
        "print(viewer.proc.pid, flush=True)\n"
        "time.sleep(60)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    owner = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True, env=env)
    try:
        line = owner.stdout.readline() if owner.stdout else ""
        assert line.strip().isdigit(), line
        served = int(line)
        os.kill(served, 0)  # it runs
        owner.send_signal(signal.SIGKILL)
        owner.wait(EXIT_S)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                os.kill(served, 0)
            except ProcessLookupError:
                break
            if open(f"/proc/{served}/stat").read().split()[2] == "Z":  # exited, not yet reaped
                break
            time.sleep(0.1)
        else:
            os.kill(served, signal.SIGKILL)
            pytest.fail("the served viewer outlived the command that started it")
    finally:
        if owner.poll() is None:
            owner.kill()
            owner.wait()
