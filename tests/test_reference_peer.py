"""The stdlib reference peer (examples/reference_peer.py), written from docs/protocol.md, closes the
loop with the real plant and servo bridge processes, with and without a key: every datagram it
sends is accepted, and the bridge receives exactly the torques it computed."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil.bench.options import free_ports

ROOT = Path(__file__).resolve().parents[1]
PEER = ROOT / "examples" / "reference_peer.py"
SCENARIO = "iv_b1_no_faults"  # second-order plant, no faults: cheap enough for CI
STEPS = 300


def _start(command: list[str], out: Path, name: str) -> subprocess.Popen:
    proc = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=open(out / f"{name}.stderr", "w"), text=True
    )
    line = proc.stdout.readline() if proc.stdout else ""
    assert line.startswith("READY"), f"{name}: {line!r} {(out / f'{name}.stderr').read_text()[-2000:]}"
    return proc


@pytest.mark.bench
@pytest.mark.timeout(120)
@pytest.mark.parametrize("keyed", [False, True], ids=["no key", "key"])
def test_the_reference_peer_closes_the_loop_with_the_real_processes(tmp_path, keyed):
    plant_port, peer_port, bridge_port = free_ports(3)
    at = {name: f"127.0.0.1:{port}" for name, port in
          (("plant", plant_port), ("peer", peer_port), ("bridge", bridge_port))}  # fmt: skip
    key = []
    if keyed:
        (tmp_path / "key").write_text("a passphrase shared by the bench and the peer\n")
        key = ["--key-file", str(tmp_path / "key")]
    common = ["--scenario", SCENARIO, "--duration", str(STEPS / 1000), "--out", str(tmp_path), *key]
    procs = []
    try:
        procs.append(_start([sys.executable, "-m", "servo_bridge.bridge", *common, "--bind", at["bridge"],
                             "--plant", at["plant"], "--poll", "block", "--exit-after-s", "20"],
                            tmp_path, "bridge"))  # fmt: skip
        procs.append(_start([sys.executable, str(PEER), "--bind", at["peer"], "--bridge", at["bridge"],
                             "--kp", "2e4", "--kd", "2e4", "--report", str(tmp_path / "peer.json"),
                             "--exit-after-s", "20", *key], tmp_path, "peer"))  # fmt: skip
        procs.append(_start([sys.executable, "-m", "plant_server.server", *common, "--mode", "lockstep",
                             "--autostart", "--bind", at["plant"], "--controller", at["peer"],
                             "--notify", at["peer"], at["bridge"], "--poll", "block"],
                            tmp_path, "plant"))  # fmt: skip
        codes = [proc.wait(timeout=90) for proc in reversed(procs)]
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert codes == [0, 0, 0], [
        (tmp_path / f"{n}.stderr").read_text()[-1500:] for n in ("plant", "peer", "bridge")
    ]
    peer = json.loads((tmp_path / "peer.json").read_text())
    bridge = json.loads((tmp_path / "bridge.json").read_text())
    plant = json.loads((tmp_path / "plant.json").read_text())
    # the peer understood every datagram the plant sent, and ended on the plant's STOP
    assert peer["rejected"] == {} and peer["stopped"] and peer["states"] >= STEPS
    # the bridge accepted every COMMAND the peer sent: none rejected, its first contact authenticated
    command = bridge["links"]["command"]
    assert command["rejected"] == 0, command["rejected_by_reason"]
    assert command["received"] == peer["commands"]
    (contact,) = [p for p in command["peers"] if p["type"] == "COMMAND"]  # (the plant's STOP is another)
    assert contact["from"] == at["peer"] and contact["authenticated"] is keyed
    # ... and it drove the servos with exactly the torques the peer computed, step by step
    arrays = np.load(tmp_path / "bridge.npz")
    sent = dict(zip(peer["steps"], peer["torques"], strict=True))
    used = arrays["step"]
    assert len(used) >= STEPS
    np.testing.assert_array_equal(arrays["commanded"], np.array([sent[int(k)] for k in used]))
    # the plant took every step, with the bridge's delivered torque each time
    assert plant["steps"] == STEPS, plant
    assert plant["links"]["delivered"]["rejected"] == 0
