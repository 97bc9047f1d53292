"""Sequence and replay windows that no datagram can capture, CONTROL only from the launcher, and no
DELIVERED taken for a step whose STATE was not sent: over real UDP, against real processes.

The processes run alone (``hil controller``, ``hil bridge``, ``hil plant``) with the test's sockets
as their peers, so every datagram, forged or real, is one the test packed itself; the last test
runs the whole bench with the launcher's wiring (``--control-from``).
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from host_load import EXIT_S

from hil.io.protocol import (
    FIELDS,
    RESYNC_AFTER,
    SEQ_WINDOW,
    ControlCode,
    LinkStats,
    MessageType,
    decode,
    encode,
)

KEY = b"k" * 32
STATE = np.zeros((len(FIELDS[MessageType.STATE]), 3))
COMMAND = np.zeros((len(FIELDS[MessageType.COMMAND]), 3))


def _values(kind: MessageType, fill: float = 0.0) -> np.ndarray:
    return np.full((len(FIELDS[kind]), 3), fill)


# --- the windows themselves (LinkStats, no process) ------------------------------------------------


def _data(seq: int, step: int | None = None, send: int | None = None, key: bytes | None = None) -> bytes:
    return encode(
        MessageType.STATE, seq, seq if step is None else step, 0, values=STATE, send_time_ns=send, key=key
    )


def test_one_datagram_far_ahead_is_held_and_the_counters_stay_meaningful():
    """seq 2^30 ahead: rejected as `sequence`, the window stays, and no loss is counted for it (the
    old counters read 2,147,471,647 after such a jump). Gaps and late arrivals inside the window are
    counted exactly once."""
    stats = LinkStats("state")
    expect = {MessageType.STATE}
    for seq in range(10):
        assert stats.accept(_data(seq), expect, ("127.0.0.1", 1)) is not None
    assert stats.accept(_data(9 + (1 << 30)), expect, ("127.0.0.1", 2)) is None
    assert stats.rejected["sequence"] == 1 and stats.lost == 0 and stats.last_seq == 9
    for seq in (10, 13, 14, 11):  # 12 never arrives, 11 comes late
        assert stats.accept(_data(seq), expect, ("127.0.0.1", 1)) is not None
    assert stats.lost == 1 and stats.received == 14
    assert stats.accept(_data(14 + SEQ_WINDOW + 1), expect, ("127.0.0.1", 1)) is None  # just beyond


def test_a_rejected_datagram_does_not_count_as_lost_and_moves_nothing():
    """A datagram of the real sender rejected after its integrity checks (non-finite values) is not a
    gap; a DELIVERED for a step not yet sent neither. Neither moves the window."""
    stats = LinkStats("delivered", max_step=5)
    expect = {MessageType.DELIVERED}
    values = _values(MessageType.DELIVERED)
    for seq in range(3):
        stats.accept(encode(MessageType.DELIVERED, seq, seq, 0, values=values), expect)
    bad = values.copy()
    bad[0, 0] = np.nan
    assert stats.accept(encode(MessageType.DELIVERED, 3, 3, 0, values=bad), expect) is None
    assert stats.accept(encode(MessageType.DELIVERED, 4, 6, 0, values=values), expect) is None  # unsent
    assert stats.accept(encode(MessageType.DELIVERED, 5, 5, 0, values=values), expect) is not None
    assert stats.rejected["nonfinite"] == 1 and stats.rejected["unsent_step"] == 1
    assert stats.lost == 0 and stats.received == 4 and stats.last_seq == 5


def test_a_real_peer_whose_replies_are_refused_never_falls_behind_its_own_window():
    """A bridge tricked by forged commands into answering steps the plant has not sent: its replies
    are refused (``unsent_step``), many more than the window is wide. They still move the window,
    because their sender is the window's own: its next real reply is taken, nothing counts as lost,
    and it is not locked out. The same numbers from another source move nothing."""
    stats = LinkStats("delivered", max_step=10)
    expect = {MessageType.DELIVERED}
    values = _values(MessageType.DELIVERED)
    bridge, forger = ("127.0.0.1", 1), ("127.0.0.1", 2)
    for seq in range(5):
        assert stats.accept(encode(MessageType.DELIVERED, seq, seq, 0, values=values), expect, bridge)
    for seq in range(5, 5 + 3 * SEQ_WINDOW):  # refused: steps far beyond the last sent
        assert (
            stats.accept(encode(MessageType.DELIVERED, seq, 10**6 + seq, 0, values=values), expect, bridge)
            is None
        )
    seq = 5 + 3 * SEQ_WINDOW
    assert stats.accept(encode(MessageType.DELIVERED, seq, 7, 0, values=values), expect, bridge) is not None
    assert stats.rejected["unsent_step"] == 3 * SEQ_WINDOW and stats.rejected["sequence"] == 0
    assert stats.lost == 0
    # a forger's refused datagrams, ahead of the window, move nothing: the bridge's next one is taken
    for k in range(1, 3 * SEQ_WINDOW):
        stats.accept(encode(MessageType.DELIVERED, seq + k, 10**6, 0, values=values), expect, forger)
    assert (
        stats.accept(encode(MessageType.DELIVERED, seq + 1, 8, 0, values=values), expect, bridge) is not None
    )


def test_a_window_moves_only_to_a_sender_that_confirms_it_while_the_window_is_quiet():
    """A forger far ahead, interleaved with a live peer, never captures the window however many it
    sends; a peer that restarted (the window quiet) is followed after RESYNC_AFTER datagrams, with
    an event."""
    events: list[str] = []
    stats = LinkStats("state", on_peer=lambda kind, info: events.append(kind))
    expect = {MessageType.STATE}
    real, forger = ("127.0.0.1", 1), ("127.0.0.1", 2)
    stats.accept(_data(1000, step=0), expect, real)
    for i in range(1, 50):
        assert stats.accept(_data(1_000_000 + i), expect, forger) is None
        assert stats.accept(_data(1000 + i, step=i), expect, real) is not None
    assert stats.resynchronised == 0 and stats.last_seq == 1049
    for i in range(RESYNC_AFTER - 1):  # the peer restarted: seq from 0 again, nothing else arrives
        assert stats.accept(_data(i, step=50 + i), expect, real) is None
    assert stats.accept(_data(RESYNC_AFTER - 1, step=60), expect, real) is not None
    assert (
        stats.resynchronised == 1 and stats.last_seq == RESYNC_AFTER - 1 and "peer_resynchronised" in events
    )
    assert stats.lost == 0  # a restart is not loss


def test_the_replay_window_moves_only_with_datagrams_the_receiver_used():
    """With a key: a datagram stamped 1 h ahead is held (`future`); one the receiver discarded never
    moves the window, so later real ones are not replays."""
    stats = LinkStats("state", key=KEY)
    expect = {MessageType.STATE}
    now = time.time_ns()
    for i in range(5):
        message = stats.accept(_data(i, send=now + i * 1_000_000, key=KEY), expect, ("127.0.0.1", 1))
        assert message is not None
        stats.use(message)
    hour = 3600 * 10**9
    assert stats.accept(_data(5, send=now + hour, key=KEY), expect, ("127.0.0.1", 2)) is None
    assert stats.rejected["future"] == 1
    late = stats.accept(_data(6, step=1, send=now + 900_000_000, key=KEY), expect, ("127.0.0.1", 1))
    assert late is not None  # accepted, then discarded by the receiver (an old step): not used
    stats.discard("out_of_order")
    for i in range(7, 12):
        message = stats.accept(_data(i, send=now + i * 1_000_000, key=KEY), expect, ("127.0.0.1", 1))
        assert message is not None, i
        stats.use(message)
    assert stats.rejected["replay"] == 0


# --- real processes ---------------------------------------------------------------------------------


def _socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(5.0)
    return sock


def _start(module: str, *args: str) -> tuple[subprocess.Popen, tuple[str, int]]:
    proc = subprocess.Popen(
        [sys.executable, "-m", module, "--scenario", "demo_realtime", "--bind", "127.0.0.1:0", *args],
        stdout=subprocess.PIPE,
        text=True,
    )
    line = proc.stdout.readline() if proc.stdout else ""
    assert line.startswith("READY"), line
    host, port = line.split()[2].rsplit(":", 1)
    return proc, (host, int(port))


def _stop(
    proc: subprocess.Popen, address, sock: socket.socket, key: bytes | None = None, code: int = 0
) -> None:
    """Stop a process; ``code``: the exit it must give (3 when it recorded a failing event)."""
    sock.sendto(encode(MessageType.CONTROL, 0, 0, 0, code=ControlCode.STOP, key=key), address)
    try:
        assert proc.wait(timeout=EXIT_S) == code
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(EXIT_S)


def _report(path: Path, name: str) -> dict:
    return json.loads((path / f"{name}.json").read_text())


@pytest.mark.bench
def test_a_state_2_to_the_30_ahead_does_not_lock_the_controller_out(tmp_path):
    """The controller gets STATE k (seq k) from the test's plant socket and answers each with COMMAND
    k. A forger on another local port sends one state with seq 2^30 ahead, then a stream of 20
    consecutive ones there: every later real state is still answered, the forged ones never are,
    and the counters say what happened."""
    plant, forger, bridge = _socket(), _socket(), _socket()
    proc, controller = _start(
        "controller_client.client", "--poll", "block", "--bridge", f"127.0.0.1:{bridge.getsockname()[1]}",
        "--out", str(tmp_path), "--exit-after-s", "10",
    )  # fmt: skip
    try:

        def exchange(k: int) -> None:
            plant.sendto(encode(MessageType.STATE, k, k, k * 1_000_000, values=STATE), controller)
            answer = decode(bridge.recvfrom(4096)[0], {MessageType.COMMAND})
            assert answer.step == k

        for k in range(50):
            exchange(k)
        far = 49 + (1 << 30)
        forger.sendto(encode(MessageType.STATE, far, 50, 50_000_000, values=STATE), controller)
        for k in range(50, 70):
            forger.sendto(encode(MessageType.STATE, far + k, 10**6 + k, 0, values=STATE), controller)
            exchange(k)
        for k in range(70, 120):
            exchange(k)
        _stop(proc, controller, plant)
    finally:
        if proc.poll() is None:
            proc.kill()
        for s in (plant, forger, bridge):
            s.close()
    state = _report(tmp_path, "controller")["links"]["state"]
    assert state["received"] == 120 and state["rejected_by_reason"]["sequence"] == 21
    assert state["lost"] == 0 and state["resynchronised"] == 0 and state["last_seq"] == 119


@pytest.mark.bench
def test_the_bridge_is_locked_out_while_a_forger_holds_its_window_then_follows_the_real_controller(tmp_path):
    """A forger reaches the bridge first and keeps sending consistent commands; the real controller's
    are refused meanwhile, so after the peer timeout the bridge records peer_locked_out (the run
    cannot pass silently). When the forger stops, the bridge re-synchronises to the real controller
    within RESYNC_AFTER datagrams and answers it again (the old bridge stayed locked out)."""
    real, forger, plant = _socket(), _socket(), _socket()
    proc, bridge = _start(
        "servo_bridge.bridge", "--poll", "block", "--backend", "ideal", "--plant",
        f"127.0.0.1:{plant.getsockname()[1]}", "--out", str(tmp_path), "--exit-after-s", "10",
    )  # fmt: skip
    plant.settimeout(0.2)
    answered: list[int] = []
    try:

        def drain() -> None:
            while True:
                try:
                    answered.append(decode(plant.recvfrom(4096)[0], {MessageType.DELIVERED}).step)
                except TimeoutError:
                    return

        for i in range(30):  # the forger first, far from where the controller will start
            forger.sendto(encode(MessageType.COMMAND, 5_000_000 + i, i, 0, values=COMMAND), bridge)
            time.sleep(0.002)
        drain()
        forged = len(answered)
        start = time.monotonic()
        k = 0
        while time.monotonic() - start < 0.4:  # both send; the forger keeps the window
            forger.sendto(encode(MessageType.COMMAND, 5_000_030 + k, 30 + k, 0, values=COMMAND), bridge)
            real.sendto(encode(MessageType.COMMAND, k, 10_000 + k, 0, values=COMMAND), bridge)
            k += 1
            time.sleep(0.003)
        drain()
        assert not [s for s in answered if s >= 10_000], "a real command was used while the forger held on"
        for j in range(k, k + 40):  # the forger has stopped
            real.sendto(encode(MessageType.COMMAND, j, 10_000 + j, 0, values=COMMAND), bridge)
            time.sleep(0.002)
        drain()
        _stop(proc, bridge, real, code=3)  # it recorded peer_locked_out: a failed loop
    finally:
        if proc.poll() is None:
            proc.kill()
        for s in (real, forger, plant):
            s.close()
    assert forged >= 25
    followed = [s - 10_000 for s in answered if s >= 10_000]
    assert followed and followed[0] <= k + RESYNC_AFTER and followed[-1] == k + 39
    report = _report(tmp_path, "bridge")
    kinds = [e["kind"] for e in report["events"]]
    assert kinds.count("peer_locked_out") == 1 and kinds.count("peer_resynchronised") == 1
    assert report["links"]["command"]["rejected_by_reason"]["sequence"] >= k


def _plant(tmp_path: Path, controller: socket.socket, *args: str) -> tuple[subprocess.Popen, tuple[str, int]]:
    return _start(
        "plant_server.server", "--autostart", "--poll", "block", "--controller",
        f"127.0.0.1:{controller.getsockname()[1]}", "--notify", "--out", str(tmp_path), *args,
    )  # fmt: skip


@pytest.mark.bench
def test_a_delivered_stamped_an_hour_ahead_does_not_make_the_real_ones_replays(tmp_path):
    """Lockstep plant with a key; the test is its controller and bridge. At step 20 a DELIVERED for an
    old step, stamped 1 h ahead, arrives first (the old plant discarded it as out of order, yet it
    moved the replay window, and every later real one was a replay), and at step 40 one for the
    current step. Both are held as `future`; every real DELIVERED is taken: no missed frame, and
    each step applied the torque the test sent for it. (That a datagram the receiver discards
    never moves the window is test_the_replay_window_moves_only_with_datagrams_the_receiver_used.)"""
    key_file = tmp_path / "key"
    key_file.write_bytes(KEY.hex().encode())
    from hil.io.keys import read_key

    key = read_key(str(key_file))
    sock, other = _socket(), _socket()
    proc, plant = _plant(
        tmp_path, sock, "--mode", "lockstep", "--duration", "0.08", "--key-file", str(key_file),
        "--lockstep-timeout-s", "2",
    )  # fmt: skip
    hour = 3600 * 10**9
    seq = 0
    answered: set[int] = set()
    try:
        while 79 not in answered:  # a state sent again (the plant's resend when the answer is late
            # on a loaded host) is answered again: a duplicate, which the plant discards
            state = decode(sock.recvfrom(4096)[0], {MessageType.STATE}, key)
            k = state.step
            values = _values(MessageType.DELIVERED)
            values[0] = k + 1.0
            if k in (20, 40) and k not in answered:
                ahead = _values(MessageType.DELIVERED, 7e5)
                step = k - 5 if k == 20 else k
                stamp = time.time_ns() + hour
                forged = encode(
                    MessageType.DELIVERED, seq, step, 0, values=ahead, send_time_ns=stamp, key=key
                )
                other.sendto(forged, plant)
                seq += 1
                time.sleep(0.01)  # it arrives first
            sock.sendto(
                encode(MessageType.DELIVERED, seq, k, state.sim_time_ns, values=values, key=key), plant
            )
            seq += 1
            answered.add(k)
        assert proc.wait(timeout=EXIT_S) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        sock.close()
        other.close()
    report = _report(tmp_path, "plant")
    link = report["links"]["delivered"]
    assert report["missed_frames"] == 0 and report["steps"] == 80
    assert link["rejected_by_reason"]["replay"] == 0 and link["rejected_by_reason"]["future"] == 2
    applied = np.load(tmp_path / "plant.npz")["applied"]
    assert np.array_equal(applied[:, 0], np.arange(80) + 1.0)


@pytest.mark.bench
def test_a_spoofer_never_wins_the_race_for_a_step_whose_state_was_not_sent(tmp_path):
    """Real-time plant at 20 Hz, no key; the test is its bridge. Each time STATE k arrives, a spoofer on
    another local port sends DELIVERED k+1 (7e5 N m) at once, before the plant has sent STATE k+1; the
    test's bridge answers k. The old plant applied the spoofer's torque at every step (and then
    discarded the real reply as a duplicate). Now it is rejected (`unsent_step`): each spoof that
    reached the plant a millisecond or more before STATE k+1 left it is never applied."""
    sock, spoofer = _socket(), _socket()
    proc, plant = _plant(tmp_path, sock, "--rate", "20", "--duration", "1.5", "--watchdog-ms", "2000")
    spoofs: dict[int, int] = {}  # step -> wall time (ns) after the spoof left
    sends: dict[int, int] = {}  # step -> the plant's send time of its STATE
    try:
        while True:
            try:
                state = decode(sock.recvfrom(4096)[0], {MessageType.STATE})
            except TimeoutError:
                break
            k = state.step
            sends[k] = state.send_time_ns
            spoofer.sendto(
                encode(MessageType.DELIVERED, 1000 + k, k + 1, 0, values=_values(MessageType.DELIVERED, 7e5)),
                plant,
            )
            spoofs[k + 1] = time.time_ns()
            values = _values(MessageType.DELIVERED, 1.0)
            sock.sendto(encode(MessageType.DELIVERED, k, k, state.sim_time_ns, values=values), plant)
            if k == 29:
                break
        assert proc.wait(timeout=EXIT_S) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        sock.close()
        spoofer.close()
    plant_rows = np.load(tmp_path / "plant.npz")
    applied = plant_rows["applied"][:, 0]
    early = [k for k, t in spoofs.items() if k in sends and t + 1_000_000 < sends[k]]
    assert len(early) >= 10, (len(early), "the test itself was too slow to judge")
    assert not [k for k in early if k < len(applied) and applied[k] == 7e5]
    link = _report(tmp_path, "plant")["links"]["delivered"]
    assert link["rejected_by_reason"]["unsent_step"] >= len(early)


@pytest.mark.bench
def test_control_from_a_random_local_socket_is_ignored_and_counted(tmp_path):
    """A real run under the launcher: STOP, PAUSE and RESET from a random local socket to the plant, and
    STOP to the controller and the bridge, are rejected (`control_sender`) and the run goes its full
    length; the launcher's own STOP still stops the plant at once at the end."""
    from hil.bench.launcher import Bench
    from hil.bench.options import BenchOptions

    bench = Bench(BenchOptions(duration=1.0, out=str(tmp_path / "run"), rerun="off", record=False))
    bench.start()
    bench.control(ControlCode.START)
    time.sleep(0.2)
    rogue = _socket()
    for code in (ControlCode.PAUSE, ControlCode.RESET, ControlCode.STOP):
        rogue.sendto(encode(MessageType.CONTROL, 0, 0, 0, code=code), bench.address("plant"))
    for name in ("controller", "bridge"):
        rogue.sendto(encode(MessageType.CONTROL, 0, 0, 0, code=ControlCode.STOP), bench.address(name))
    rogue.close()
    bench.wait()
    summary = bench.collect()
    assert bench.failure is None and summary["steps"] == 1000
    reports = {name: _report(tmp_path / "run", name) for name in ("plant", "controller", "bridge")}
    assert reports["plant"]["links"]["delivered"]["rejected_by_reason"]["control_sender"] == 3
    assert reports["controller"]["links"]["state"]["rejected_by_reason"]["control_sender"] == 1
    assert reports["bridge"]["links"]["command"]["rejected_by_reason"]["control_sender"] == 1
    assert not [e for e in summary["events"] if e["kind"] == "reset"]
