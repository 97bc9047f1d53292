"""For the MAVLink tests and bench/bench_mavlink.py: the stand-in as a subprocess (:class:`StandIn`),
a ground-station-like client that speaks real MAVLink 2 to it on loopback (:class:`Client`), and
the bridge's backend driven in real time (:func:`make_servos`, :func:`drive`; run as a module it is
a bridge process to kill: ``python -m servo_bridge.mavlink_testing DEVICE SECONDS VEHICLE OUT``)."""

from __future__ import annotations

import subprocess
import sys
import time

from hil.bench.options import free_ports
from servo_bridge.mavlink_link import connect, drain, mavlink


class StandIn:
    """``hil fake-vehicle`` on a free loopback port (``udpin`` or ``tcpin``)."""

    def __init__(self, *args: str, kind: str = "udp", port: int | None = None, tmp=None) -> None:
        self.kind = kind
        self.port = port or free_ports(1)[0]
        self.args = list(args)
        self.tmp = tmp
        self.proc: subprocess.Popen | None = None
        self.start()

    @property
    def listen(self) -> str:
        return f"{self.kind}in:127.0.0.1:{self.port}"

    @property
    def device(self) -> str:
        """What a client connects to."""
        return f"udpout:127.0.0.1:{self.port}" if self.kind == "udp" else f"tcp:127.0.0.1:{self.port}"

    def start(self) -> None:
        command = [sys.executable, "-m", "servo_bridge.fake_vehicle", "--device", self.listen]
        command += ["--duration", "60", *self.args]
        if self.tmp is not None:
            command += ["--report", str(self.tmp / f"vehicle-{self.port}.json")]
        self.proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        assert line.startswith("READY fake-vehicle"), line + self.proc.stderr.read()

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


class Client:
    """A ground station on the stand-in: every message it receives is kept, by type."""

    def __init__(self, device: str, key: bytes | None = None, system: int = 255) -> None:
        self.conn = connect(device, system, 190, key=key)
        self.seen: list = []
        self.pending: list = []
        self.heartbeat()
        assert self.wait("HEARTBEAT", 5.0) is not None

    def heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def pump(self) -> list:
        msgs = drain(self.conn)
        self.seen.extend(msgs)
        self.pending.extend(msgs)
        del self.pending[:-5000]
        return msgs

    def wait(self, kind: str, timeout_s: float, where=lambda m: True):
        """The first message of ``kind`` received and not yet waited for (older ones of that kind
        are dropped), within ``timeout_s``."""
        end = time.monotonic() + timeout_s
        while True:
            self.pump()
            for i, msg in enumerate(self.pending):
                if msg.get_type() == kind and where(msg):
                    older = [m for m in self.pending[:i] if m.get_type() != kind]
                    self.pending = older + self.pending[i + 1 :]
                    return msg
            if time.monotonic() > end:
                return None
            time.sleep(0.002)

    def fresh(self) -> None:
        """Forget everything received so far."""
        self.pump()
        self.seen.clear()
        self.pending.clear()

    def collect(self, kind: str, seconds: float) -> list:
        end = time.monotonic() + seconds
        out = []
        while time.monotonic() < end:
            out += [m for m in self.pump() if m.get_type() == kind]
            time.sleep(0.002)
        return out

    def command(self, cmd: int, *params) -> None:
        self.conn.mav.command_long_send(1, 1, cmd, 0, *[*params, 0, 0, 0, 0, 0, 0, 0][:7])

    def ack(self, cmd: int, *params, timeout_s: float = 3.0):
        self.pump()
        self.command(cmd, *params)
        msg = self.wait("COMMAND_ACK", timeout_s, lambda m: m.command == cmd)
        return None if msg is None else msg.result

    def param(self, name: str) -> float | None:
        self.conn.mav.param_request_read_send(1, 1, name.encode(), -1)
        msg = self.wait("PARAM_VALUE", 3.0, lambda m: m.param_id == name)
        return None if msg is None else msg.param_value

    def set_param(self, name: str, value: float) -> None:
        self.conn.mav.param_set_send(1, 1, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32)
        assert self.wait("PARAM_VALUE", 3.0, lambda m: m.param_id == name) is not None

    def interval(self, msg_id: int, interval_us: float):
        return self.ack(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)

    def texts(self) -> list[str]:
        """The STATUSTEXTs seen, their chunks joined."""
        out, parts = [], {}
        for m in self.seen:
            if m.get_type() != "STATUSTEXT":
                continue
            if not m.id:
                out.append(m.text)
                continue
            parts[m.id] = parts.get(m.id, "") + m.text
            if len(m.text) < 50:
                out.append(parts.pop(m.id))
        return out

    def output(self, servo: int, timeout_s: float = 2.0) -> int | None:
        port, field = divmod(servo - 1, 16)
        self.fresh()
        msg = self.wait("SERVO_OUTPUT_RAW", timeout_s, lambda m: m.port == port)
        return None if msg is None else getattr(msg, f"servo{field + 1}_raw")

    def override(self, **channels: int) -> None:
        """RC_CHANNELS_OVERRIDE: ``ch9=1650``; the others left alone (65535 on 1-8, 0 on 9-18)."""
        chans = [65535] * 8 + [0] * 10
        for name, value in channels.items():
            chans[int(name[2:]) - 1] = value
        self.conn.mav.rc_channels_override_send(1, 1, *chans)

    def close(self) -> None:
        self.conn.close()


def vehicle_file(tmp_path, **changes) -> str:
    """The stand-in's vehicle file with some ``[vehicle]`` fields changed (``command="do_set_servo"``)."""
    from hil.config.loading import PACKAGE_DIR

    text = (PACKAGE_DIR / "vehicles" / "standin.toml").read_text()
    for key, value in changes.items():
        lines = text.splitlines()
        at = next((i for i, line in enumerate(lines) if line.startswith(f"{key} =")), None)
        if at is None:  # a field the file leaves at its default: add it to [vehicle]
            lines.insert(lines.index("[vehicle]") + 1, f"{key} = {value}")
        else:
            lines[at] = f"{key} = {value}"
        text = "\n".join(lines) + "\n"
    path = tmp_path / f"vehicle-{len(list(tmp_path.glob('vehicle-*.toml')))}.toml"
    path.write_text(text)
    return str(path)


def parameter_file_for(tmp_path, vehicle: str = "standin") -> str:
    """``hil vehicle params`` of a vehicle file, for the stand-in's ``--params``."""
    from hil.config.vehicle import load_vehicle, parameter_file

    path = tmp_path / "vehicle.param"
    path.write_text(parameter_file(load_vehicle(vehicle)))
    return str(path)


def make_servos(device: str, out, vehicle: str = "standin", lockstep: bool = False, **kw):
    """The bridge's MAVLink backend in this process (the bench's own class, on real MAVLink)."""
    from hil.config.scenario import build_fault_schedule, load_scenario
    from hil.config.vehicle import load_vehicle
    from hil.core.faults import FaultyActuator
    from hil.realtime.node import Node
    from servo_bridge.mavlink_backend import MavlinkServos

    node = Node("bridge", out)
    faulty = FaultyActuator(build_fault_schedule(load_scenario("mavlink_no_fault")))
    faulty.deliver(0.0, [0.0, 0.0, 0.0])  # compile its kernel first, as the bridge does before READY
    faulty.reset()
    return MavlinkServos(load_vehicle(vehicle), device, faulty, node, 0.001, lockstep, **kw), node


def drive(servos, seconds: float, t0: float = 0.0, until=None) -> list[tuple[float, float, bool]]:
    """Real time at 1 kHz: a sinusoidal torque on every axis (one full lever travel each second).
    Returns (wall time, step gap, in failsafe) per step; stops early when ``until()`` is true."""
    import math

    rows = []
    start = time.monotonic()
    last = start
    k = 0
    while time.monotonic() - start < seconds:
        t = t0 + k * 0.001
        torque = [3e5 * math.sin(2 * math.pi * t)] * 3
        servos.deliver(t, torque)
        now = time.monotonic()
        rows.append((now, now - last, servos.in_failsafe))
        last = now
        if until is not None and until():
            break
        k += 1
        delay = start + k * 0.001 - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    return rows


if __name__ == "__main__":  # a bridge process to kill -9: DEVICE SECONDS VEHICLE_FILE OUT
    import sys
    from pathlib import Path

    servos, node = make_servos(sys.argv[1], Path(sys.argv[4]), vehicle=sys.argv[3])
    print("DRIVING", flush=True)
    drive(servos, float(sys.argv[2]))
