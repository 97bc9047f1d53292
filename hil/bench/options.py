"""The options of ``hil run`` (:class:`BenchOptions`), the process names and modules it starts, and
the links between them.
"""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

from hil.realtime.timing import PEER_TIMEOUT_MS, check_time_scale

PROCESSES = ("plant", "controller", "bridge")
MODULES = {
    "plant": "plant_server.server",
    "controller": "controller_client.client",
    "bridge": "servo_bridge.bridge",
    "recorder": "recorder.recorder",
}


def free_ports(n: int) -> list[int]:
    sockets = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    for s in sockets:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in sockets]
    for s in sockets:
        s.close()
    return ports


@dataclass
class BenchOptions:
    scenario: str = "demo_realtime"
    duration: float | None = None
    mode: str = "realtime"
    rate: float | None = None
    time_scale: float = 1.0  # real time: simulated seconds per wall second (0.5 = half speed)
    controller: str | None = None
    smdo: str | None = None
    backend: str = "scenario"
    plant_model: str | None = None
    timer: str = "spin"
    overrun_policy: str = "catch_up"
    max_overruns: int = 1000
    watchdog_ms: float = 100.0
    failsafe: str = "hold"
    out: str | None = None
    ready_timeout_s: float = 120.0
    # block | busy | expect; default: busy in lockstep; in real time the plant blocks (its timer
    # decides) and the controller and bridge expect the next periodic datagram
    poll: str | None = None
    record: bool = True  # the recorder process: one MCAP per run, live Rerun
    rerun: str = "auto"  # auto | connect[=URL] | serve-web | save=PATH | off
    mcap: str | None = None  # default: the run directory's name with .mcap
    pin: bool = True  # plant alone on the first CPU, the other processes on the rest (see cpu_plan)
    netem: dict[str, str] = field(default_factory=dict)  # link (state|command|delivered) -> netem spec
    netem_seed: int = 1
    key_file: str | None = None  # shared key: every bench datagram HMAC-authenticated
    vehicle: str = "standin"  # MAVLink backend: the vehicle file
    fake_vehicle: bool = True  # MAVLink backend: start `hil fake-vehicle` as the vehicle
    vehicle_args: list[str] = field(default_factory=list)  # extra arguments for the fake vehicle

    def netem_specs(self) -> dict:
        """Parsed netem specs per link; errors name the link, the spec and the reason."""
        from hil.core.netem import NetemError, parse

        specs = {}
        for link, text in self.netem.items():
            if link not in LINKS:
                raise BenchError(f"--netem {link}=...: unknown link {link!r}; choose from {', '.join(LINKS)}")
            try:
                spec = parse(text)
            except NetemError as exc:
                raise BenchError(f"--netem {link}: {exc}") from None
            if spec.steps is not None and (self.mode != "lockstep" or link != "command"):
                raise BenchError(
                    f"--netem {link}='{text}': a delay of whole steps works in lockstep on the command link"
                )
            specs[link] = spec
        return specs

    def check_time_scale(self, step_s: float) -> None:
        """:func:`hil.realtime.timing.check_time_scale` for the whole bench, before anything starts."""
        timeouts = {"--watchdog-ms": self.watchdog_ms, "the peers' silence timeout": PEER_TIMEOUT_MS}
        try:
            check_time_scale(self.time_scale, step_s, timeouts, self.mode, self.backend == "mavlink")
        except ValueError as exc:
            raise BenchError(str(exc)) from None

    extra: dict[str, list[str]] = field(default_factory=dict)  # per-process extra arguments


class BenchError(RuntimeError):
    pass


def _default_out(scenario: str) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("logs") / f"run-{stamp}-{scenario}"


# link -> (sender, receiver): where a proxy sits when the link is impaired
LINKS = {
    "state": ("plant", "controller"),
    "command": ("controller", "bridge"),
    "delivered": ("bridge", "plant"),
}


