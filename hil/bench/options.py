"""The options of ``hil run`` (:class:`BenchOptions`), the process names and modules it starts, and
the links between them.

``hil run`` offers the options of its processes that are marked ``run`` in
:mod:`hil.realtime.options`, from those very definitions, and its own (:data:`LAUNCHER_OPTIONS`);
:class:`BenchOptions` has one field per option, generated from the same definitions.
"""

from __future__ import annotations

import argparse
import socket
import time
from dataclasses import dataclass, field, fields, make_dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.realtime.options import PROCESS_OPTIONS, WATCHDOG, Option, option, output_dir
from hil.realtime.timing import PEER_TIMEOUT_MS, READY_TIMEOUT_S, check_time_scale

PROCESSES = ("plant", "controller", "bridge")
MODULES = {
    "plant": "plant_server.server",
    "controller": "controller_client.client",
    "bridge": "servo_bridge.bridge",
    "recorder": "recorder.recorder",
    "vehicle": "servo_bridge.fake_vehicle",
}


def free_ports(n: int) -> list[int]:
    sockets = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    for s in sockets:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in sockets]
    for s in sockets:
        s.close()
    return ports


class _NetemLinks(argparse.Action):
    """``--netem LINK=SPEC``, repeatable: a dict link -> spec (the last spec of a link counts)."""

    def __call__(self, parser, namespace, text, option_string=None) -> None:
        link, sep, spec = text.partition("=")
        if not sep:
            parser.error(f"--netem: {text!r} is not LINK=SPEC (a link: {', '.join(LINKS)})")
        links = {**(getattr(namespace, self.dest) or {}), link.strip(): spec.strip().strip("'\"")}
        setattr(namespace, self.dest, links)


LAUNCHER_OPTIONS = (
    option("--out", type=output_dir, help="run directory (default logs/run-DATE-TIME-SCENARIO)"),
    option(
        "--record",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="the recorder process: one MCAP per run, live Rerun (default on; --no-record: neither)",
    ),
    option(
        "--netem",
        action=_NetemLinks,
        default={},
        metavar="LINK=SPEC",
        help="impair a link (state, command, delivered) with a netem spec, e.g. state='delay 20ms 5ms'; "
        "in lockstep, command='steps N' delays by N whole steps",
    ),
    option(
        "--fake-vehicle",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="mavlink backend: start `hil fake-vehicle` as the vehicle (default on)",
    ),
    option(
        "--lockstep-schedule",
        choices=("shared", "split"),
        default="shared",
        help="lockstep: shared = plant, controller and bridge on one CPU with blocking receives (robust "
        "under load); split = the plant alone on one CPU, the others polling on the rest (faster on an "
        "idle machine without the recorder, far slower under load; docs/bench.md)",
    ),
    option(
        "--cpu-latency",
        choices=("hold", "off"),
        default="hold",
        help="hold = keep the CPUs out of their idle halt for the run (a 0 us request on "
        "/dev/cpu_dma_latency: no hop waits for a halted CPU to wake; idle CPUs poll, and it needs "
        "root); off = leave them (docs/bench.md)",
    ),
)
"""``hil run``'s own options: what it does itself, not what it hands to a process."""


def _owners() -> dict[Option, tuple[str, ...]]:
    """Each option marked ``run``, in the order the processes define them, and the processes that have it."""
    owners: dict[Option, tuple[str, ...]] = {}
    for name, options in PROCESS_OPTIONS.items():
        for opt in options:
            if opt.run:
                owners[opt] = (*owners.get(opt, ()), name)
    return owners


OWNERS = _owners()
RUN_OPTIONS = tuple(OWNERS)
"""The processes' options that ``hil run`` offers and forwards, each once."""


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """``hil run``'s options: its own, then the processes', grouped by the processes they go to."""
    for opt in LAUNCHER_OPTIONS:
        opt.add_to(parser)
    groups: dict[tuple[str, ...], Any] = {}
    for opt, owners in OWNERS.items():
        if owners not in groups:
            groups[owners] = parser.add_argument_group(f"options of the {', '.join(owners)}")
        opt.add_to(groups[owners])


def _field(opt: Option) -> tuple[str, Any, Any]:
    """The dataclass field of an option: its name and default (a fresh copy of a list or a dict)."""
    default = opt.default
    if isinstance(default, list | dict):
        return opt.dest, Any, field(default_factory=default.copy)
    return opt.dest, Any, field(default=default)


if TYPE_CHECKING:  # the fields are made at import time from the definitions: typed as Any

    class _RunOptions:
        def __init__(self, **fields: Any) -> None: ...
        def __getattr__(self, name: str) -> Any: ...

else:
    _RunOptions = make_dataclass(
        "_RunOptions", [_field(opt) for opt in (*LAUNCHER_OPTIONS, *RUN_OPTIONS)], kw_only=True
    )


@dataclass(kw_only=True)
class BenchOptions(_RunOptions):
    """One field per option of ``hil run`` (generated from :data:`LAUNCHER_OPTIONS` and
    :data:`RUN_OPTIONS`: the names and defaults of the command line), and the settings below,
    which only code sets."""

    ready_timeout_s: float = READY_TIMEOUT_S  # every process READY by then (< the peers' START_TIMEOUT_S)
    # block | busy | expect; default: busy in lockstep; in real time the plant blocks (its timer
    # decides) and the controller and bridge expect the next periodic datagram
    poll: str | None = None
    mcap: str | None = None  # default: RUN/RUN.mcap, inside the run directory (launcher.run_mcap)
    pin: bool = True  # plant alone on the first CPU, the other processes on the rest (see cpu_plan)
    netem_seed: int = 1
    vehicle_args: list[str] = field(default_factory=list)  # extra arguments for the fake vehicle
    extra: dict[str, list[str]] = field(default_factory=dict)  # per-process extra arguments

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> BenchOptions:
        """The options of a parsed ``hil run`` command line."""
        return cls(**{f.name: getattr(args, f.name) for f in fields(cls) if hasattr(args, f.name)})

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
        timeouts = {WATCHDOG.flag: self.watchdog_ms, "the peers' silence timeout": PEER_TIMEOUT_MS}
        try:
            check_time_scale(self.time_scale, step_s, timeouts, self.mode, self.backend == "mavlink")
        except ValueError as exc:
            raise BenchError(str(exc)) from None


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
