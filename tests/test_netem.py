"""netem semantics: delay distributions (KS), loss and Gilbert-Elliott bursts, duplication,
reordering, corruption (rejected downstream), the zero impairment through a real proxy, and a
deterministic lockstep delay equal to the in-process actuation delay."""

from __future__ import annotations

import socket
from dataclasses import replace

import numpy as np
import pytest
from host_load import EXIT_S
from scipy import stats

from hil.bench.launcher import run_bench
from hil.bench.options import BenchError, BenchOptions, free_ports
from hil.config.scenario import load_scenario
from hil.core.netem import Impairment, NetemError, parse
from hil.io.protocol import FIELDS, MessageType, ProtocolError, decode, encode
from hil.sim.simulator import simulate
from netem_proxy.proxy import NetemProxy

KS_LEVEL = 0.01  # reject the distribution only when p < 1 %


def delays(text: str, n: int = 5000, seed: int = 3) -> np.ndarray:
    imp = Impairment(parse(text), seed)
    return np.array([imp.schedule(b"x", 0.0)[0][0] for _ in range(n)])


def test_parse_reads_netem_vocabulary():
    s = parse(
        "delay 20ms 5ms 25% distribution normal loss 1% duplicate 0.5% corrupt 0.1% reorder 10% gap 3 "
        "rate 1mbit limit 50"
    )
    assert (s.delay_s, s.jitter_s, s.delay_correlation, s.distribution) == (0.02, 0.005, 0.25, "normal")
    assert (s.loss_model, s.loss, s.duplicate, s.corrupt) == ("random", 0.01, 0.005, 0.001)
    assert (s.reorder, s.reorder_gap, s.rate_bps, s.limit) == (0.1, 3, 1e6, 50)
    ge = parse("loss gemodel 2% 30% 90% 1%")
    assert (ge.ge_p, ge.ge_r, ge.ge_1h, ge.ge_1k) == (0.02, 0.3, 0.9, 0.01)
    assert parse("").is_zero


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("delay twenty", "is not a time"),
        ("loss 120%", "outside 0-100%"),
        ("distribution cauchy", "is not one of"),
        ("reorder 5%", "needs a delay"),
        ("jitter 5ms", "unknown word"),
        ("delay", "expected after"),
    ],
)
def test_bad_specs_say_why(text, reason):
    with pytest.raises(NetemError, match=reason):
        parse(text)


def test_uniform_delay_matches_netem_by_ks():
    """No distribution: uniform in [D - J, D + J)."""
    sample = delays("delay 20ms 5ms")
    assert stats.kstest(sample, stats.uniform(loc=0.015, scale=0.010).cdf).pvalue > KS_LEVEL
    assert stats.kstest(sample, stats.norm(loc=0.020, scale=0.005).cdf).pvalue < KS_LEVEL  # it can tell


def test_normal_delay_matches_by_ks():
    sample = delays("delay 20ms 3ms distribution normal")
    assert stats.kstest(sample, stats.norm(loc=0.020, scale=0.003).cdf).pvalue > KS_LEVEL
    assert stats.kstest(sample, stats.uniform(loc=0.017, scale=0.006).cdf).pvalue < KS_LEVEL


def test_correlation_keeps_the_mean_and_correlates_successive_delays():
    sample = delays("delay 20ms 5ms 75%", n=20000)
    assert abs(sample.mean() - 0.020) < 3e-4
    assert np.corrcoef(sample[:-1], sample[1:])[0, 1] > 0.5
    assert abs(np.corrcoef(*(lambda d: (d[:-1], d[1:]))(delays("delay 20ms 5ms", 20000)))[0, 1]) < 0.05


def test_pareto_has_its_heavy_right_tail():
    sample = delays("delay 20ms 5ms distribution pareto", n=20000)
    assert abs(sample.mean() - 0.020) < 5e-4 and stats.skew(sample) > 2.0


def _fraction(text: str, attribute: str, n: int = 20000, seed: int = 5) -> float:
    imp = Impairment(parse(text), seed)
    for _ in range(n):
        imp.schedule(b"0123456789", 0.0)
    return getattr(imp.stats, attribute) / n


@pytest.mark.parametrize(
    ("text", "attribute", "p"),
    [
        ("loss 10%", "lost", 0.10),
        ("duplicate 5%", "duplicated", 0.05),
        ("corrupt 2%", "corrupted", 0.02),
        ("delay 10ms reorder 25%", "reordered", 0.25),
    ],
)
def test_rates_within_statistical_bounds(text, attribute, p):
    n = 20000
    observed = _fraction(text, attribute, n)
    assert abs(observed - p) < 4 * np.sqrt(p * (1 - p) / n), observed  # 4 sigma


def test_gilbert_elliott_bursts_have_the_expected_mean_length():
    """gemodel p r (1-h = 100 %, 1-k = 0): bursts of losses last 1/r packets on average; the
    loss rate is p / (p + r)."""
    imp = Impairment(parse("loss gemodel 2% 25%"), 9)
    lost = np.array([not imp.schedule(b"x", 0.0) for _ in range(200000)])
    edges = np.flatnonzero(np.diff(np.concatenate([[0], lost.astype(int), [0]])))
    bursts = edges[1::2] - edges[::2]
    assert abs(bursts.mean() - 1 / 0.25) < 0.1 * 4.0
    assert abs(lost.mean() - 0.02 / 0.27) < 0.01


def test_corrupted_packets_are_rejected_downstream():
    imp = Impairment(parse("corrupt 100%"), 2)
    good = encode(MessageType.STATE, 1, 1, 1, values=np.zeros((len(FIELDS[MessageType.STATE]), 3)))
    for _ in range(500):
        ((_, bad),) = imp.schedule(good, 0.0)
        assert bad != good
        with pytest.raises(ProtocolError):
            decode(bad)


def test_zero_impairment_through_a_real_proxy_keeps_order_and_loses_nothing():
    """2000 datagrams in windows of 100: each window is sent at once, then read back before the
    next, so the proxy's socket never holds more than a window (a loaded host that reads it late
    cannot overflow it: a loss here is the proxy's)."""
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(EXIT_S)
    proxy = NetemProxy(("127.0.0.1", free_ports(1)[0]), receiver.getsockname(), parse(""))
    import threading

    thread = threading.Thread(target=proxy.run, args=(10 * EXIT_S,), daemon=True)  # stopped below
    thread.start()
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    n, window = 2000, 100
    got = []
    try:
        for first in range(0, n, window):
            for k in range(first, first + window):
                sender.sendto(k.to_bytes(4, "little"), proxy.address)
            while len(got) < first + window:
                got.append(int.from_bytes(receiver.recv(64), "little"))
    except TimeoutError:
        pass
    proxy.stop = True
    thread.join(EXIT_S)
    assert got == list(range(n))
    assert proxy.impair["forward"].stats.lost == 0 and proxy.impair["forward"].stats.reordered == 0


@pytest.mark.bench
def test_lockstep_step_delay_equals_in_process_actuation_delay(tmp_path):
    n = 5
    summary = run_bench(
        BenchOptions(
            scenario="iv_b2_fault_c",
            duration=0.6,
            mode="lockstep",
            out=str(tmp_path),
            netem={"command": f"steps {n}"},
            record=False,
        ),
        log=lambda *_: None,
    )
    plant = np.load(tmp_path / "plant.npz")
    scenario = load_scenario("iv_b2_fault_c").with_duration(0.6)
    scenario = replace(scenario, scenario=replace(scenario.scenario, actuation_delay_steps=n))
    reference = simulate(scenario, "fpbsmc", True)
    assert summary["netem"]["command"]["steps"] == n
    assert np.abs(plant["truth"][:, 0] - reference.attitude).max() <= 1e-9
    assert np.abs(plant["applied"] - reference.delivered_torque).max() <= 1e-9
    undelayed = simulate(load_scenario("iv_b2_fault_c").with_duration(0.6), "fpbsmc", True)
    assert np.abs(plant["applied"] - undelayed.delivered_torque).max() > 1.0  # the delay did act


def test_step_delay_is_refused_outside_lockstep():
    with pytest.raises(BenchError, match="lockstep on the command link"):
        BenchOptions(netem={"command": "steps 3"}).netem_specs()


def test_latency_study_link_reproduces_a_fixed_step_delay():
    """The study's in-process link with a fixed delay of N ms (h = 1 ms, no jitter) is exactly the
    simulator's actuation delay of N steps; with 0 ms it is no delay at all."""
    from hil.studies.latency import run_case

    scenario = load_scenario("iv_b2_fault_c").with_duration(2.5)
    for n in (0, 3):
        row = run_case("iv_b2_fault_c", "fpbsmc", float(n), 0.0, 2.5, seed=1)
        delayed = replace(scenario, scenario=replace(scenario.scenario, actuation_delay_steps=n))
        from hil.sim.metrics import compute_metrics

        expected = compute_metrics(delayed, simulate(delayed, "fpbsmc", True))
        assert row["peak_error_rad"] == expected["peak_error_rad"]
        assert row["rms_error_after_tf_rad"] == pytest.approx(expected["rms_error_after_tf_rad"], rel=1e-12)


@pytest.mark.bench
def test_run_with_netem_reports_the_applied_impairment(tmp_path):
    summary = run_bench(
        BenchOptions(
            duration=1.5,
            out=str(tmp_path / "run"),
            rerun="off",
            netem={"state": "delay 3ms 1ms", "delivered": "loss 10%"},
        ),
        log=lambda *_: None,
    )
    state = summary["netem"]["state"]["report"]["forward"]
    assert state["packets"] == summary["links"]["state"]["sent"] and state["lost"] == 0
    assert 2.9 < state["delay_ms"]["mean"] < 3.1
    delivered = summary["netem"]["delivered"]["report"]["forward"]
    # 10 % loss, within 4 sigma of the packets the proxy saw: a loaded host that starves the loop
    # leaves fewer of them (a run answered 86 steps of 1500, and lost 14), not a wider loss
    n = delivered["packets"]
    assert n > 0 and abs(delivered["lost"] / n - 0.1) < 4 * np.sqrt(0.1 * 0.9 / n), (delivered["lost"], n)
    links = summary["links"]
    assert links["delivered"]["sent"] == links["delivered"]["received"] + links["delivered"]["lost"]
    # every datagram the proxy dropped is counted lost; beyond those, only the last few of the
    # run may be missing (still in flight when the plant stopped, e.g. in a host stall)
    at_end = links["delivered"]["lost_at_end"]
    assert delivered["lost"] <= links["delivered"]["lost"] <= delivered["lost"] + at_end
    # a few in flight at the end; a stall of the host near the end leaves up to one per
    # millisecond of it unanswered (the run's own measure of the stall)
    assert at_end <= 5 + int(summary["longest_stall_ms"] or 0), (at_end, summary["longest_stall_ms"])
    from mcap.reader import make_reader

    with open(tmp_path / "run" / "run.mcap", "rb") as f:  # the MCAP is inside the run directory
        events = [m for _, c, m in make_reader(f).iter_messages(topics=["/events"])]
    assert len(events) >= 5  # three fault segments and two netem reports


def test_the_proxy_relays_only_its_links_sender_and_replies_go_only_to_it():
    """With --accept-from (hil run gives each proxy its link's sender), a stranger's datagrams are
    counted (foreign) and dropped: the proxy relayed a flood to the receiver from the one address
    it trusts, and the last writer became the one the replies went to. The receiver's own replies
    still reach the sender; a forged reply to the proxy's back socket is dropped."""
    import threading

    receiver, sender, stranger = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(3))
    for s in (receiver, sender, stranger):
        s.bind(("127.0.0.1", 0))
        s.settimeout(EXIT_S)
    proxy = NetemProxy(
        ("127.0.0.1", free_ports(1)[0]), receiver.getsockname(), parse(""),
        accept_from={sender.getsockname()},
    )  # fmt: skip
    thread = threading.Thread(target=proxy.run, args=(10 * EXIT_S,), daemon=True)  # stopped below
    thread.start()
    try:
        sender.sendto(b"real-0", proxy.address)
        data, back = receiver.recvfrom(64)  # back: the proxy's back socket
        assert data == b"real-0"
        for _ in range(50):
            stranger.sendto(b"junk", proxy.address)
        stranger.sendto(b"forged reply", back)  # to the back socket, as if the receiver replied
        sender.sendto(b"real-1", proxy.address)
        assert receiver.recv(64) == b"real-1"  # the junk before it never came through
        receiver.sendto(b"reply", back)
        assert sender.recv(64) == b"reply"  # the reply goes to the sender, not to the stranger
        stranger.settimeout(0.2)
        with pytest.raises(TimeoutError):
            stranger.recv(64)
    finally:
        proxy.stop = True
        thread.join(EXIT_S)
        for s in (receiver, sender, stranger):
            s.close()
    assert proxy.foreign == 51 and proxy.report()["foreign"] == 51
