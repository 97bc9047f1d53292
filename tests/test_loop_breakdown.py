"""The loop latency, hop by hop (docs/bench.md, "The loop latency by part").

- the endpoint's kernel timestamp: a real datagram over loopback is stamped by the kernel
  (SO_TIMESTAMPNS) after its sender's header stamp and before the sender's sendto returned, and
  read after that; the handler sees the stamps of the datagram it is given;
- a real-time run and a lockstep run through the real processes: every complete step (its state
  used by the controller, its command by the bridge, its delivered torque back at the plant) has
  all eight parts, each non-negative; the parts add up exactly to the plant's own wall-clock stamps
  of the step, and the plant's monotonic loop latency is never below their sum (the residual).
  Invariants of causality and of the join, not of timing: a loaded machine cannot fail them.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from hil.bench.summary import BREAKDOWN_PARTS, loop_breakdown, print_summary
from hil.io.protocol import LAYOUTS, MessageType, decode
from hil.realtime.transport import Endpoint


def test_the_endpoint_stamps_the_kernel_arrival_and_the_read_of_each_datagram():
    sender = Endpoint(("127.0.0.1", 0), "sender")
    receiver = Endpoint(("127.0.0.1", 0), "receiver")
    try:
        assert receiver.kernel_stamps  # Linux: SO_TIMESTAMPNS is set
        seen: list[tuple[int, int, int, int]] = []

        def handle(data: bytes, source) -> None:
            message = decode(data)
            seen.append((message.step, message.send_time_ns, receiver.arrival_ns, receiver.read_ns))

        # the first socket to ask for timestamps turns them on in the kernel by deferred work:
        # until then a datagram gets no stamp when queued, and recvmsg stamps it when read. A
        # datagram sent and read first, and a pause, let that happen (a process's endpoint exists
        # long before its run starts).
        payload_rows = np.zeros((len(LAYOUTS[MessageType.STATE].fields), 3))
        sender.send("state", receiver.address, MessageType.STATE, 99, 0, values=payload_rows)
        time.sleep(0.05)
        receiver.receive_all(lambda data, source: None)
        sent_at = []
        for step in range(3):
            sender.send(
                "state",
                receiver.address,
                MessageType.STATE,
                step,
                0,
                values=np.zeros((len(LAYOUTS[MessageType.STATE].fields), 3)),
            )
            sent_at.append((sender.send_ns, time.time_ns()))  # the header's stamp; sendto returned
        time.sleep(0.02)
        before_read = time.time_ns()
        assert receiver.receive_all(handle) == 3
        assert [s[0] for s in seen] == [0, 1, 2]
        for (step, header, arrival, read), (send_ns, returned) in zip(seen, sent_at, strict=True):
            assert header == send_ns  # the header carries the stamp the sender kept
            # loopback: the kernel queues the datagram inside the sender's sendto
            assert send_ns <= arrival <= returned, (step, arrival - send_ns, returned - arrival)
            assert read >= before_read > arrival  # read after the 20 ms sleep: not the arrival
        assert len({s[2] for s in seen}) == 3  # each datagram its own stamp, not the last one's
    finally:
        sender.close()
        receiver.close()


def _complete_steps(run) -> np.ndarray:
    """From the logs themselves: the steps the controller and the bridge used and whose delivered
    torque reached the plant."""
    plant, controller, bridge = (np.load(run / f"{name}.npz") for name in ("plant", "controller", "bridge"))
    back = np.flatnonzero(np.isfinite(plant["loop_latency_ns"]))
    return np.intersect1d(np.intersect1d(back, controller["step"].astype(int)), bridge["step"].astype(int))


@pytest.mark.bench
@pytest.mark.parametrize("mode", ["realtime", "lockstep"])
def test_the_parts_of_every_complete_step_are_there_and_add_up(tmp_path, mode):
    from hil.bench.launcher import run_bench
    from hil.bench.options import BenchOptions

    options = BenchOptions(scenario="demo_realtime", duration=1.0, mode=mode, out=str(tmp_path), record=False)
    summary = run_bench(options, log=lambda *a, **k: None)
    complete = _complete_steps(tmp_path)
    assert len(complete) > 0, summary["links"]
    breakdown = summary["loop_breakdown"]
    assert breakdown == loop_breakdown(tmp_path)
    assert breakdown["complete_steps"] == len(complete)  # the stamps of every complete step are there
    # each part of each complete step, from the logs: present and causal (never negative)
    plant, controller, bridge = (np.load(tmp_path / f"{n}.npz") for n in ("plant", "controller", "bridge"))
    logs = {"plant": plant, "controller": controller, "bridge": bridge}
    total = np.zeros(len(complete))
    for name, log, column in BREAKDOWN_PARTS:
        data = logs[log]
        if log == "plant":
            values = data[column][complete]
        else:
            row = {int(s): i for i, s in enumerate(data["step"])}
            values = data[column][[row[int(k)] for k in complete]]
        assert np.isfinite(values).all() and (values >= 0).all(), (name, values.min())
        total += values
    # the parts telescope to the plant's own stamps: the state's send to the delivered torque's read
    resent = json.loads((tmp_path / "plant.json").read_text())["state_resent"]
    exact = total == plant["wall_loop_ns"][complete]
    assert np.count_nonzero(~exact) == breakdown["sum_differs_from_wall_loop"]
    if mode == "realtime":
        assert exact.all()  # the plant never resends a state in real time
    else:
        assert np.count_nonzero(~exact) <= resent  # a resent state: the controller used a later copy
    # the plant's loop latency (monotonic, from before the state's encode to after the delivered
    # torque's decode) holds the parts' window: the residual is never negative (1 us of rounding)
    residual = plant["loop_latency_ns"][complete] - total
    assert residual.min() >= -1000, residual.min()
    assert breakdown["residual_us"]["min"] == pytest.approx(residual.min() / 1e3)
    lines: list[str] = []
    print_summary(summary, lines.append)
    text = "\n".join(lines)
    assert "loop latency by part" in text and "sum of the parts" in text
    for name, _, _ in BREAKDOWN_PARTS:
        assert name.replace("_", " ") in text
    if mode == "realtime":
        assert "torque from STATE(k) applied at step k+1" in text
        assert 0.0 <= summary["applied_from_previous_state"] <= 1.0
