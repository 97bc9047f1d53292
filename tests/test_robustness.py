"""Authenticated links, floods and dead peers: nothing forged, garbled or stale moves the plant."""

from __future__ import annotations

import json
import socket
import time

import numpy as np
import pytest
from host_load import HostWatch
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.bench.launcher import Bench
from hil.bench.options import BenchOptions
from hil.io.protocol import FIELDS, REPLAY_WINDOW_NS, ControlCode, LinkStats, MessageType, decode, encode

KEY = b"k" * 32
OTHER = b"o" * 32


def _state(seq=1, send=1_000_000_000, key=KEY, **kw):
    return encode(
        MessageType.STATE,
        seq,
        seq,
        0,
        values=np.zeros((len(FIELDS[MessageType.STATE]), 3)),
        send_time_ns=send,
        key=key,
        **kw,
    )


def test_with_a_key_forged_truncated_replayed_and_late_datagrams_are_rejected():
    stats = LinkStats("state", key=KEY)
    expect = {MessageType.STATE}

    def used(data):  # accepted and used by the receiver: only a used datagram moves the replay window
        message = stats.accept(data, expect)
        assert message is not None
        stats.use(message)

    used(_state(1))  # valid
    used(_state(3, send=1_000_000_300))
    used(_state(2, send=1_000_000_200))  # reordered inside the window: fine
    cases = {
        "auth": _state(4, send=1_000_000_400, key=OTHER),  # forged: a tag made with another key
        "unauthenticated": _state(5, send=1_000_000_500, key=None),  # no tag at all (CRC only)
        "size": _state(6, send=1_000_000_600)[:-5],  # truncated
        "replay": _state(3, send=1_000_000_300),  # the same datagram again
    }
    for reason, data in cases.items():
        before = stats.rejected[reason]
        assert stats.accept(data, expect) is None, reason
        assert stats.rejected[reason] == before + 1, reason
    late = _state(7, send=1_000_000_300 - REPLAY_WINDOW_NS - 1)  # reordered beyond the window
    assert stats.accept(late, expect) is None and stats.rejected["replay"] == 2
    tampered = bytearray(_state(8, send=1_000_000_800))
    tampered[40] ^= 0x01  # a changed value under a valid-looking tag
    assert stats.accept(bytes(tampered), expect) is None and stats.rejected["auth"] == 2
    assert stats.received == 3


@settings(max_examples=400, deadline=None)
@given(
    st.sampled_from([MessageType.STATE, MessageType.COMMAND, MessageType.DELIVERED, MessageType.TIMING]),
    st.integers(0, 400),
    st.integers(1, 255),
)
def test_every_byte_change_of_an_authenticated_datagram_is_rejected(kind, position, flip):
    good = encode(kind, 1, 1, 1, values=np.ones((len(FIELDS[kind]), 3)), key=KEY)
    bad = bytearray(good)
    bad[position % len(bad)] ^= flip
    with pytest.raises(Exception) as info:
        decode(bytes(bad), key=KEY)
    assert type(info.value).__name__ == "ProtocolError"


def _junk(rng: np.random.Generator, good: bytes) -> bytes:
    choice = rng.integers(4)
    if choice == 0:
        return rng.bytes(int(rng.integers(0, 300)))
    data = bytearray(good)
    if choice == 1:
        data[int(rng.integers(len(data)))] ^= int(rng.integers(1, 256))
        return bytes(data)
    if choice == 2:
        return bytes(data[: int(rng.integers(len(data)))])
    return good  # a valid layout with a forged (wrong-key) tag: the most dangerous kind


@pytest.mark.bench
def test_a_flood_at_the_running_plant_moves_nothing(tmp_path):
    """With a key, 5000 random, mutated, truncated and forged DELIVERED datagrams carrying 1e9 N m
    at the plant during a real-time run: no crash, every step taken, and not one forged torque
    applied; every junk datagram is counted (rejected, or rate-limited before decoding)."""
    key_file = tmp_path / "key"
    key_file.write_text("bench key for the flood test")
    bench = Bench(BenchOptions(duration=2.0, out=str(tmp_path / "run"), rerun="off", key_file=str(key_file)))
    bench.start()
    bench.control(ControlCode.START)
    time.sleep(0.3)
    forged = encode(MessageType.DELIVERED, 1, 100, 0, values=np.full((5, 3), 1e9), key=OTHER)
    rng = np.random.default_rng(4)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    n = 5000
    for i in range(n):
        sender.sendto(_junk(rng, forged), bench.address("plant"))
        if i % 50 == 0:
            time.sleep(0.005)
    sender.close()
    bench.wait()
    summary = bench.collect()
    assert bench.failure is None and summary["steps"] == 2000
    plant = np.load(tmp_path / "run" / "plant.npz")
    assert np.abs(plant["applied"]).max() < 1e8
    delivered = summary["links"]["delivered"]
    assert delivered["rejected"] + _rate_limited(tmp_path) >= n
    assert delivered["sent"] == delivered["received"] + delivered["lost"]
    assert summary["tracking"]["finite"]  # the bound itself is the real-time test's (tests/test_bench.py)


def _rate_limited(tmp_path) -> int:
    import json

    return json.loads((tmp_path / "run" / "plant.json").read_text()).get("rate_limited", 0)


@pytest.mark.parametrize("victim", ["controller", "bridge", "recorder"])
@pytest.mark.bench
def test_kill_9_of_a_peer_is_noticed_failsafe_applied_and_logged(tmp_path, victim):
    from mcap.reader import make_reader

    bench = Bench(BenchOptions(duration=2.0, out=str(tmp_path / "run"), rerun="off"))
    bench.start()
    with HostWatch(3.0) as watch:  # the host's own stalls, over the run (its probe starts first)
        bench.control(ControlCode.START)
        time.sleep(0.8)
        killed = time.time_ns()
        bench.procs[victim].kill()
        bench.wait()
        summary = bench.collect()
        events = summary["events"]

        def first(kind, process):
            found = [
                e
                for e in events
                if e["kind"] == kind and e["process"] == process and e["wall_time_ns"] > killed
            ]
            return (found[0]["wall_time_ns"] - killed) / 1e6 if found else None

        # detection: the 100 ms timeouts plus slack (the figures are bench_robustness's); later
        # than that, or not before the run ended, only by a stall of the host in the same window
        # (the probe's, or the run's own): then skipped, with the figures
        limit_ms = 100.0 + 400.0
        stall = summary["longest_stall_ms"]
        if victim == "controller":
            assert bench.failure and "controller" in bench.failure
            watch.judge(
                first("controller_silent", "bridge"), limit_ms, "the bridge noticed the controller", stall
            )
            watch.judge(first("watchdog", "plant"), limit_ms, "the plant's watchdog (failsafe)", stall)
        elif victim == "bridge":
            assert bench.failure and "bridge" in bench.failure
            watch.judge(first("watchdog", "plant"), limit_ms, "the plant's watchdog (failsafe)", stall)
        else:
            assert summary["steps"] == 2000  # the loop went on without its recorder
            watch.judge(
                first("recorder_died", "launcher"), limit_ms, "the launcher noticed the recorder", stall
            )
    if victim != "recorder":
        with open(bench.mcap_path, "rb") as f:  # the log was finished properly
            assert make_reader(f).get_summary().statistics.message_count > 1000


@pytest.mark.bench
def test_the_bridge_enforces_its_torque_limit_whatever_the_controller_sends(tmp_path):
    from hil.bench.launcher import run_bench

    options = BenchOptions(
        scenario="iv_b2_fault_c",
        duration=0.5,
        mode="lockstep",
        out=str(tmp_path / "run"),
        rerun="off",
        record=False,
    )
    options.extra = {"bridge": ["--torque-limit-Nm", "1e5"]}
    summary = run_bench(options, log=lambda *_: None)
    controller = np.load(tmp_path / "run" / "controller.npz")
    bridge = np.load(tmp_path / "run" / "bridge.npz")
    assert np.abs(controller["torque"]).max() > 1e6  # FPBSMC asks for millions at the start
    assert np.abs(bridge["commanded"]).max() <= 1e5
    # the clipped run is not the one `hil sim` gives: said in the events and the verdict
    clipped = int((np.abs(controller["torque"]) > 1e5).any(axis=1).sum())
    report = json.loads((tmp_path / "run" / "bridge.json").read_text())
    assert report["commands_clipped"] == clipped > 0
    (first, *_) = [e for e in summary["events"] if e["kind"] == "command_clipped"]
    assert first["limit_Nm"] == 1e5 and first["torque_abs_max_Nm"] > 1e5 and first["count"] == 1
    assert summary["verdict"] != "healthy"
    assert any(r.startswith("command_clipped:") for r in summary["verdict_reasons"])


@pytest.mark.parametrize(
    "seconds",
    [
        pytest.param(5.0, id="ci-5s"),
        # 10 minutes of run, plus start-up and the summary on a loaded machine
        pytest.param(600.0, id="soak-10min", marks=[pytest.mark.slow, pytest.mark.timeout(1800)]),
    ],
)
@pytest.mark.bench
def test_soak(tmp_path, seconds):
    """A long real-time run (CI runs 5 s; `pytest -m slow` runs the 10-minute soak): memory of every
    process grows less than 5 MB from ready to end, and simulated time does not drift from wall
    time by more than a step (the smallest lateness of the last 1000 steps). Overruns are
    reported, not asserted (they are the machine's), see bench/bench_robustness.py."""
    from hil.bench.launcher import run_bench

    summary = run_bench(
        BenchOptions(duration=seconds, out=str(tmp_path / "run"), rerun="off"), log=lambda *_: None
    )
    assert summary["steps"] == int(seconds * 1000)
    for name, p in summary["processes"].items():
        assert p["rss_mb_at_end_of_run"] - p["rss_mb_at_ready"] < 5.0, name
    assert summary["drift_us"] < 1000.0  # no drift beyond one step
    assert summary["tracking"]["finite"]
