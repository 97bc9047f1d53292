"""The UDP bench end to end: real processes, real sockets on 127.0.0.1, bounded in time.

- lockstep over UDP reproduces the in-process simulator exactly (doubles on the wire);
- a short real-time run closes the loop inside the prescribed bound, its summary is complete,
  its counters add up, and malformed datagrams fired at every process are rejected and counted
  while the processes keep stepping;
- the plant's watchdog fires when the bridge is killed mid-run, and the launcher names it.
"""

from __future__ import annotations

import re
import socket
import time

import numpy as np
import pytest
from host_load import ATTEMPTS, EXIT_S, stall_named, stalled

from hil.bench.launcher import Bench, run_bench
from hil.bench.options import BenchError, BenchOptions
from hil.config.scenario import load_scenario
from hil.io.protocol import FIELDS, ControlCode, MessageType, decode, encode
from hil.io.telemetry import CLASSES
from hil.realtime.timing import STALL_MS, torque_age_ms
from hil.sim.simulator import simulate

REQUIRED = {"mode", "rate_hz", "steps", "overruns", "lateness_us", "execution_us", "loop_latency_us",
            "torque_age_ms", "links", "tracking", "failsafe_events"}  # fmt: skip


@pytest.mark.parametrize(
    ("scenario", "duration"),
    [("iv_b2_fault_c", 0.6), ("demo_realtime", 0.4)],  # second-order + ideal; 9-DOF + BLDC servos
)
@pytest.mark.bench
def test_lockstep_over_udp_equals_the_in_process_simulator(tmp_path, scenario, duration):
    summary = run_bench(
        BenchOptions(scenario=scenario, duration=duration, mode="lockstep", out=str(tmp_path))
    )
    plant = np.load(tmp_path / "plant.npz")
    reference = simulate(load_scenario(scenario).with_duration(duration), *_first_case(scenario))
    assert summary["steps"] == len(reference.time)
    assert np.abs(plant["truth"][:, 0] - reference.attitude).max() <= 1e-9
    assert np.abs(plant["applied"] - reference.delivered_torque).max() <= 1e-9
    assert summary["missed_frames"] == 0
    assert summary["applied_from_same_step"] == 1.0
    assert summary["torque_age_ms"]["max"] == 0.0  # every step got its own torque


def test_torque_age_counts_from_the_step_the_torque_was_computed_for():
    # steps 0-1 before any torque; then one-step-old torque; a 3-step stall; fresh again
    applied = np.array([-1, -1, 1, 2, 3, 3, 3, 3, 7, 8])
    age = torque_age_ms(applied, 1e-3)
    assert np.isnan(age[:2]).all()
    np.testing.assert_allclose(age[2:], [1.0, 1.0, 1.0, 2.0, 3.0, 4.0, 1.0, 1.0])


def test_the_longest_stall_is_the_worst_of_the_plants_three_clocks():
    from hil.bench.summary import longest_stall_ms

    quiet_clocks = {"lateness_us": {"max": 3000.0}, "loop_latency_us": {"max": 3700.0}}
    assert longest_stall_ms({**quiet_clocks, "torque_age_ms": {"max": 33.0}}) == 33.0  # a peer stalled
    assert longest_stall_ms({**quiet_clocks, "torque_age_ms": {"max": None}}) == 3.7
    assert longest_stall_ms({"lateness_us": {"max": 41_000.0}, "torque_age_ms": {"max": 2.0}}) == 41.0
    assert longest_stall_ms({}) is None


def _first_case(name):
    s = load_scenario(name).scenario
    return s.controllers[0], s.observer[0]


def _junk(kind: MessageType) -> list[bytes]:
    good = encode(kind, 1, 1, 1, values=np.zeros((len(FIELDS[kind]), 3)))
    nan = bytearray(good)
    nan[40:48] = b"\xff" * 8  # a NaN in the first value
    return [b"", b"garbage", b"XXXX" + good[4:], good[:-3], bytes(nan)]


def _realtime_run_with_junk(out):
    bench = Bench(BenchOptions(scenario="demo_realtime", duration=2.0, out=str(out)))
    bench.start()
    bench.control(ControlCode.START)
    time.sleep(0.5)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender.bind(("127.0.0.1", 0))
    bench.junk_source = "{}:{}".format(*sender.getsockname())
    fired = {"plant": _junk(MessageType.DELIVERED), "controller": _junk(MessageType.STATE),
             "bridge": _junk(MessageType.COMMAND)}  # fmt: skip
    for name, datagrams in fired.items():
        for data in datagrams:
            sender.sendto(data, bench.address(name))
    sender.close()
    bench.wait()
    return bench, bench.collect(), fired


@pytest.mark.bench
def test_realtime_run_closes_the_loop_and_counts_bad_datagrams(tmp_path):
    """Counters and junk handling on every attempt; the bound on a run the host did not stall.

    A stall of the whole machine (measured as lateness, loop latency or torque age above 10 ms)
    feeds the plant stale torque for that long, and the FPBSMC leaves its bound from about 10 ms of
    delay (docs/latency.md). So the bound is judged on the first of up to three runs without a
    stall; if all three stalled, the test skips and says so, with the figures. The torque's age
    counts too: a stall of the controller or the bridge shows there and not in lateness or loop
    latency (a CI run on 2026-12-12 left the bound for 50 ms with both under 10 ms).
    """
    stalls = []
    for attempt in range(3):
        bench, summary, fired = _realtime_run_with_junk(tmp_path / f"run{attempt}")
        assert bench.failure is None
        assert REQUIRED <= summary.keys()
        assert summary["steps"] == 2000  # kept stepping through the junk
        assert summary["mode"] == "realtime" and summary["rate_hz"] == 1000.0
        for key in ("lateness_us", "execution_us", "loop_latency_us", "torque_age_ms"):
            assert summary[key]["p99"] is not None
        assert summary["torque_age_ms"]["p50"] >= 1.0  # real time applies the torque of an earlier step
        links = summary["links"]
        assert links["state"]["rejected"] == len(fired["controller"])
        assert links["command"]["rejected"] == len(fired["bridge"])
        assert links["delivered"]["rejected"] == len(fired["plant"])
        for name, link in links.items():
            assert link["sent"] > 0, name
            assert link["sent"] == link["received"] + link["lost"], name  # nothing unaccounted
        assert links["state"]["sent"] == summary["steps"]
        # first contact: each process named its peer's layout once, and the junk's reasons once each
        for name, link, kind in (("controller", "state", "STATE"), ("bridge", "command", "COMMAND"),
                                 ("plant", "delivered", "DELIVERED")):  # fmt: skip
            mine = [e for e in summary["events"] if e["process"] == name]
            connected = [e for e in mine if e["kind"] == "peer_connected" and e["type"] == kind]
            assert len(connected) == 1 and connected[0]["fields"] == list(FIELDS[MessageType[kind]])
            assert connected[0]["link"] == link
            junk = [e for e in mine if e["kind"] == "peer_rejected" and e["from"] == bench.junk_source]
            assert sorted(e["reason"] for e in junk) == ["checksum", "magic", "size"]
        assert summary["tracking"]["finite"]
        stall = summary["longest_stall_ms"]
        if stall < STALL_MS:
            figures = {k: summary[k] for k in ("lateness_us", "loop_latency_us", "torque_age_ms")}
            # inside the bound all along
            assert summary["tracking"]["time_outside_bound_s"] == 0.0, figures
            assert summary["failsafe_events"] == []
            return
        stalls.append(round(stall, 1))
    # Not decidable on this host right now: say so, with the figures (the lockstep tests above
    # hold the closed loop exactly, without timing).
    pytest.skip(f"the host stalled in all three runs (longest stall, ms: {stalls})")


@pytest.mark.bench
def test_watchdog_fires_when_the_bridge_dies(tmp_path):
    bench = Bench(BenchOptions(scenario="demo_realtime", duration=2.0, out=str(tmp_path), watchdog_ms=50.0))
    bench.start()
    bench.control(ControlCode.START)
    time.sleep(0.8)
    killed = time.time_ns()
    bench.procs["bridge"].kill()
    bench.wait()
    summary = bench.collect()
    assert bench.failure and "bridge" in bench.failure
    # a stall of the host before the kill may fire (and clear) the watchdog too: take the one after
    watchdog = [
        e for e in summary["failsafe_events"] if e["kind"] == "watchdog" and e["wall_time_ns"] > killed
    ]
    assert len(watchdog) == 1 and watchdog[0]["process"] == "plant"
    assert watchdog[0]["failsafe"] == "hold"
    assert 0.5 < watchdog[0]["sim_time_s"] < 1.5
    assert summary["processes"]["bridge"]["exit_code"] != 0


@pytest.mark.bench
def test_launcher_names_the_process_that_failed(tmp_path):
    """A bridge that cannot start (its port is taken) is named, with the reason it gives: its
    ``--bind`` is refused as a usage error (exit 2) before the process does anything, so the reason
    is its one line on stderr."""
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind(("127.0.0.1", 0))
    port = blocker.getsockname()[1]
    options = BenchOptions(scenario="demo_realtime", duration=0.5, out=str(tmp_path))
    options.extra = {"bridge": ["--bind", f"127.0.0.1:{port}"]}
    with pytest.raises(BenchError) as info:
        run_bench(options)
    blocker.close()
    assert "bridge" in str(info.value)
    reason = f"hil bridge: --bind: 127.0.0.1:{port}: cannot bind UDP port {port}: in use by another process"
    assert reason in (tmp_path / "bridge.stderr").read_text()
    assert reason in str(info.value)


@pytest.mark.bench
def test_pause_single_step_resume_and_reset(tmp_path):
    """The control channel: while paused the plant advances exactly one step per SINGLE_STEP;
    RESUME continues on a fresh schedule; RESET restarts the plant, and the controller and the
    bridge notice (step 0 again) and restart too."""
    from mcap.reader import make_reader

    bench = Bench(
        BenchOptions(scenario="demo_realtime", duration=2.0, out=str(tmp_path / "run"), rerun="off")
    )
    bench.start()
    bench.control(ControlCode.START)
    time.sleep(0.6)
    bench.control(ControlCode.PAUSE, seq=1)
    time.sleep(0.3)
    paused_from = time.time_ns()
    for i in range(3):
        bench.control(ControlCode.SINGLE_STEP, seq=2 + i)
        time.sleep(0.05)
    time.sleep(0.2)
    paused_to = time.time_ns()
    bench.control(ControlCode.RESUME, seq=10)
    time.sleep(0.4)
    bench.control(ControlCode.RESET, seq=11)
    bench.wait()
    summary = bench.collect()
    assert bench.failure is None
    with open(bench.mcap_path, "rb") as f:
        during = 0
        for _, _, message in make_reader(f).iter_messages(topics=["/plant/state"]):
            # the plant's send time, not the recorder's receive time: the recorder runs at idle
            # priority, and on a loaded host it reads states sent before the pause after it
            if paused_from <= message.publish_time <= paused_to:
                during += 1
    assert during == 3  # one state per single step, nothing else while paused
    kinds = {(e["process"], e["kind"]) for e in summary["events"]}
    assert ("plant", "reset") in kinds
    assert ("controller", "plant_reset") in kinds and ("bridge", "plant_reset") in kinds
    assert summary["steps"] == 2000  # after the reset it ran its full length again


def test_link_accounting_counts_the_datagrams_after_the_last_one_received():
    """The receiver sees gaps only between datagrams that arrived; the ones sent after the last
    arrival (lost, or in flight when it stopped) are counted as lost at the end (a CI run once
    read sent 913 = received 813 + gaps 99, one short)."""
    from hil.bench.summary import _link
    from hil.io.protocol import LinkStats

    receiver = LinkStats("delivered")
    for seq in [0, 1, 3, 4, 5]:  # 2 lost on the way; 6 and 7 never seen
        values = np.zeros((len(FIELDS[MessageType.DELIVERED]), 3))
        receiver.accept(encode(MessageType.DELIVERED, seq, seq, 0, values=values), {MessageType.DELIVERED})
    link = _link(8, receiver.as_dict())
    assert (link["received"], link["lost"], link["lost_at_end"]) == (5, 3, 2)
    assert link["sent"] == link["received"] + link["lost"]
    assert _link(4, LinkStats("x").as_dict())["lost"] == 4  # nothing arrived at all


@pytest.mark.bench
def test_the_controller_sees_a_plant_reset_whose_step_0_was_lost(tmp_path):
    """A real controller process, the test socket as plant and bridge. After 600 steps the plant
    resets; its step 0 is lost, and a pre-reset state arrives in the same burst as step 1. The
    controller must reset (a newer sequence number with an earlier step) and control from step 1,
    not drop the new episode as out of order until it passes step 600."""
    import json
    import subprocess
    import sys

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(5.0)
    proc = subprocess.Popen(
        [sys.executable, "-m", "controller_client.client", "--scenario", "demo_realtime", "--poll", "block",
         "--bind", "127.0.0.1:0", "--bridge", f"127.0.0.1:{sock.getsockname()[1]}", "--out", str(tmp_path),
         "--exit-after-s", "5"],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        line = proc.stdout.readline()
        assert line.startswith("READY controller"), line
        host, port = line.split()[2].rsplit(":", 1)
        controller = (host, int(port))
        state = np.zeros((len(FIELDS[MessageType.STATE]), 3))

        def send(seq, step):
            sock.sendto(encode(MessageType.STATE, seq, step, step * 1_000_000, values=state), controller)

        def command_step():
            data, _ = sock.recvfrom(4096)
            return decode(data, {MessageType.COMMAND}).step

        for k in range(600):  # one episode, in lockstep
            send(k, k)
            assert command_step() == k
        send(600, 600)  # the last state before the reset, and then (seq 601, step 0) is lost:
        send(602, 1)  # both wait in the controller's socket together
        first = command_step()  # 600 if it was used before step 1 arrived; else it was stale
        assert first in (600, 1) and (first == 1 or command_step() == 1)
        for k in range(2, 5):
            send(601 + k, k)
            assert command_step() == k
        sock.sendto(encode(MessageType.CONTROL, 0, 0, 0, code=ControlCode.STOP), controller)
        assert proc.wait(timeout=EXIT_S) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        sock.close()
    report = json.loads((tmp_path / "controller.json").read_text())
    assert [e["kind"] for e in report["events"]].count("plant_reset") == 1


def _paced_run(out, scale):
    """A real-time run at ``scale``; per step made, its deadline on the wall clock less ``k``
    wall periods (ns): the plant's send time of its state (the MCAP's publish_time) less its
    own lateness."""
    from mcap.reader import make_reader

    bench = Bench(
        BenchOptions(scenario="iv_b2_fault_c", duration=0.4, time_scale=scale, out=str(out), rerun="off")
    )
    bench.start()
    bench.control(ControlCode.START)
    bench.wait()
    summary = bench.collect()
    with open(bench.mcap_path, "rb") as f:
        sent = {}
        for _, _, m in make_reader(f).iter_messages(topics=["/plant/state"]):
            proto = CLASSES["State"]()
            proto.ParseFromString(m.data)
            sent[proto.step] = m.publish_time
    rows = np.load(out / "plant.npz")
    lateness = dict(zip(rows["step"].astype(int).ravel(), rows["lateness_ns"].ravel(), strict=True))
    period_ns = 1e6 / scale
    start = np.array([sent[k] - lateness[k] - k * period_ns for k in sorted(sent)])
    return bench, summary, start


@pytest.mark.parametrize("scale", [0.5, 2.0])
@pytest.mark.bench
def test_time_scale_paces_the_loop_in_wall_time(tmp_path, scale):
    """At time scale 0.5 each 1 ms step lasts 2 ms of wall time, at 2 it lasts 0.5 ms: the
    plant's send time of each state (the MCAP's publish_time), less that step's own lateness, is
    its deadline, and those deadlines lie ``k`` wall periods after the first. A late wake-up is
    taken out by its lateness, so this holds on a loaded machine too (a plain spacing of send
    times does not: a catch-up burst after a stall packs late steps together). The summary names
    the scale. (The recorder's receive times would not do: it runs at idle priority and reads in
    bursts.)

    The plant makes every step, unless the host stalled the run: then the plant runs open loop
    through its catch-up burst and may leave its envelope, which ends the run (a loaded host did so
    at step 131 of 400 after a stall of 49 ms of simulated time, at scale 2). So the pacing is
    checked on the steps of every attempt; a run cut short must name the host's stall in its
    verdict; the full length is asked of the first of up to three runs that did not stall, and
    the test skips, with the figures, if all three stalled."""
    stalls = []
    for attempt in range(ATTEMPTS):
        bench, summary, start = _paced_run(tmp_path / f"run{attempt}", scale)
        assert bench.failure is None
        assert summary["time_scale"] == scale and summary["rate_hz"] == 1000.0
        spread_us = np.abs(start - np.median(start)) / 1e3
        period_us = 1e3 / scale
        assert start.size > 0 and np.median(spread_us) < 0.05 * period_us, (
            np.median(spread_us),
            np.percentile(spread_us, 90),
        )
        assert summary["tracking"]["finite"]
        if summary["steps"] == 400:
            return
        # cut short: only a stall of the host may do that, and the verdict says so
        assert stalled(summary) and stall_named(summary), (summary["steps"], summary["verdict_reasons"])
        stalls.append((summary["steps"], round(summary["longest_stall_ms"], 1)))
    pytest.skip(
        f"the host stalled all {ATTEMPTS} runs and cut them short (steps made, longest stall ms: {stalls})"
    )


@pytest.mark.parametrize(
    ("options", "reason"),
    [
        ({"time_scale": 2.0, "mode": "lockstep"}, "lockstep runs as fast as the loop answers"),
        ({"time_scale": 0.5, "backend": "mavlink"}, "servos over MAVLink move in wall time"),
        ({"time_scale": 0.01}, "use a time scale of at least 0.05, or a longer --watchdog-ms"),
        ({"time_scale": 0.1, "watchdog_ms": 20.0}, "--watchdog-ms (20 ms) must span at least 5 steps"),
        ({"time_scale": float("nan")}, "must be a positive number"),
    ],
)
def test_a_time_scale_that_cannot_work_is_refused_before_anything_starts(tmp_path, options, reason):
    with pytest.raises(BenchError, match=re.escape(reason)):
        Bench(BenchOptions(scenario="iv_b2_fault_c", out=str(tmp_path / "run"), rerun="off", **options))
    assert not (tmp_path / "run" / "plant.json").exists()


def test_time_outside_the_bound_is_put_down_to_a_stall_only_within_its_window(tmp_path):
    from hil.bench.summary import STALL_RECOVERY_S, stall_attribution

    n = 2000
    applied_step = np.arange(n) - 1
    applied_step[100:141] = 99  # the controller stalled: the torque of step 99 held for 41 steps
    np.savez(
        tmp_path / "plant.npz",
        applied_step=applied_step,
        lateness_ns=np.zeros(n),
        loop_latency_ns=np.full(n, np.nan),
    )
    outside = np.zeros(n, bool)
    outside[120:201] = True  # during and just after the stall
    outside[1500:1511] = True  # long after it: the controller's own
    result = stall_attribution(outside, tmp_path, 1e-3)
    assert result["stalls"] == 1  # ages 10-41 ms at steps 109-140: one episode
    assert result["time_outside_bound_after_stall_s"] == pytest.approx(0.081)
    assert result["time_after_stall_s"] == pytest.approx(0.532)  # steps 109-640
    assert STALL_RECOVERY_S == 0.5  # the window the figure above assumes (steps 109-640)
    # the same wall stall at time scale 0.5 is half as long in simulated time: lateness of 15 ms
    # wall is 7.5 ms simulated, under the 10 ms line
    np.savez(tmp_path / "plant.npz", applied_step=np.arange(n) - 1, lateness_ns=np.full(n, 15e6),
             loop_latency_ns=np.full(n, np.nan))  # fmt: skip
    assert stall_attribution(outside, tmp_path, 1e-3, time_scale=0.5)["stalls"] == 0
    assert stall_attribution(outside, tmp_path, 1e-3, time_scale=1.0)["stalls"] == 1


# The options: each defined once (hil.realtime.options), offered by `hil run` and handed to the
# processes that have them.

PROCESS_MODULES = {
    "plant": "plant_server.server",
    "controller": "controller_client.client",
    "bridge": "servo_bridge.bridge",
    "recorder": "recorder.recorder",
    "vehicle": "servo_bridge.fake_vehicle",
}
PORTS_OF_A_RUN = {"plant": 41001, "controller": 41002, "bridge": 41003, "recorder": 41004, "vehicle": 41005,
                  "launcher": 41006}  # fmt: skip


def _process_parser(name: str):
    import argparse
    import importlib

    parser = argparse.ArgumentParser()
    importlib.import_module(PROCESS_MODULES[name]).add_arguments(parser)
    return parser


def _other_value(opt, tmp_path):
    """A value of ``opt`` that is not its default and that its validator takes (a scenario that
    loads, a key file that exists...), as the process's parser would read it back."""
    from hil.realtime.options import key_file

    if opt.settings.get("choices"):
        return next(c for c in opt.settings["choices"] if c != opt.default)
    special = {"--scenario": "iv_b1_no_faults", "--rerun": "off", "--device": "udpout:127.0.0.1:41005"}
    if opt.flag == "--foxglove":  # a TCP port this test can listen on
        import socket

        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            return f"127.0.0.1:{probe.getsockname()[1]}"
    if opt.flag in special:
        return special[opt.flag]
    kind = opt.settings.get("type")
    if kind is key_file:
        path = tmp_path / "other.key"
        path.write_text("another passphrase")
        return str(path)
    if kind is int or getattr(kind, "__name__", "").startswith("an integer"):
        return 7
    return 0.75 if kind else "x.toml"  # float, the time scale; a name or path


def test_each_process_has_exactly_the_options_of_its_definition():
    from hil.realtime.options import PROCESS_OPTIONS

    for name, options in PROCESS_OPTIONS.items():
        actions = [a for a in _process_parser(name)._actions if a.dest != "help"]
        assert [a.option_strings[0] for a in actions] == [opt.flag for opt in options], name
        assert [a.default for a in actions] == [opt.default for opt in options], name


def test_every_option_hil_run_forwards_is_defined_once_and_offered_as_defined():
    from hil.bench.options import LAUNCHER_OPTIONS, RUN_OPTIONS
    from hil.cli import build_parser
    from hil.realtime.options import PROCESS_OPTIONS

    forwarded = {opt for options in PROCESS_OPTIONS.values() for opt in options if opt.run}
    assert set(RUN_OPTIONS) == forwarded and len(RUN_OPTIONS) == len(forwarded)
    dests = [opt.dest for opt in (*RUN_OPTIONS, *LAUNCHER_OPTIONS)]
    assert len(dests) == len(set(dests)), "two definitions of one `hil run` option"
    sub = next(a for a in build_parser()._actions if a.dest == "command").choices["run"]
    offered = {a.dest: a for a in sub._actions}
    for opt in (*RUN_OPTIONS, *LAUNCHER_OPTIONS):
        action = offered[opt.dest]
        assert action.option_strings[0] == opt.flag
        settings = (opt.default, *(opt.settings.get(key) for key in ("choices", "type", "help")))
        assert (action.default, action.choices, action.type, action.help) == settings, opt.flag


def test_hil_run_with_no_options_is_the_default_bench_options():
    from hil.cli import build_parser

    args = build_parser().parse_args(["run"])
    assert BenchOptions.from_args(args) == BenchOptions()


@pytest.mark.parametrize("changed", [False, True])
def test_each_process_receives_the_values_of_the_run_options_it_has(tmp_path, changed):
    """Every `hil run` option, at its default or not, reaches each process that has it with its
    value; the launcher's own wiring parses too (the processes' parsers read the whole command)."""
    from hil.bench.launcher import _command
    from hil.bench.options import RUN_OPTIONS
    from hil.realtime.options import PROCESS_OPTIONS

    values = {opt.dest: _other_value(opt, tmp_path) if changed else opt.default for opt in RUN_OPTIONS}
    if changed:
        values["backend"] = "mavlink"  # the bridge's and the vehicle's MAVLink wiring too
    options = BenchOptions(**values)
    for name in PROCESS_MODULES:
        command = _command(name, options, PORTS_OF_A_RUN, tmp_path)
        parsed = _process_parser(name).parse_args(command[3:])
        for opt in PROCESS_OPTIONS[name]:
            if opt.run:
                assert getattr(parsed, opt.dest) == values[opt.dest], (name, opt.flag)
        if name == "vehicle" and changed:  # the bridge has --device: the vehicle it names
            assert parsed.device.endswith(":41005")
        if name != "vehicle":  # CONTROL only from the launcher (the plant, the recorder), or from the
            # plant and the launcher (the controller, the bridge)
            assert parsed.control_from == (
                ["127.0.0.1:41006"]
                if name in ("plant", "recorder")
                else ["127.0.0.1:41001", "127.0.0.1:41006"]
            )


@pytest.mark.bench
def test_the_summary_counts_time_in_the_runs_own_steps(tmp_path):
    """At --rate 500 a 1 s run is 500 steps of 2 ms: the summary's times (duration, time outside
    the bound, failsafe) used the scenario's 1 ms step and said 0.5 s."""
    summary = run_bench(
        BenchOptions(duration=1.0, mode="lockstep", rate=500.0, out=str(tmp_path), record=False),
        log=lambda *_: None,
    )
    assert summary["steps"] == 500 and summary["rate_hz"] == 500.0
    assert summary["tracking"]["duration_s"] == pytest.approx(1.0)
    assert summary["loop"]["failsafe_limit_s"] > 0
