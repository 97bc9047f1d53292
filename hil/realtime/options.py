"""The command-line options of the bench processes, each defined once, and their default ports.

Each process's ``add_arguments`` adds its group (:data:`PROCESS_OPTIONS`); ``hil run`` offers
every option marked ``run`` under the same name, from the same definition, and hands its value to
each process whose group holds it (:mod:`hil.bench.options`, :func:`hil.bench.launcher._command`).
The groups live here, below the process packages, because the launcher and ``hil`` need them and
``hil/`` imports no process package.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

from hil.core.controllers import CONTROLLERS
from hil.realtime.timing import PEER_TIMEOUT_MS, time_scale
from hil.realtime.transport import STRATEGIES

HOST = "127.0.0.1"
PORTS = {"plant": 47001, "controller": 47002, "bridge": 47003, "recorder": 47004}
"""Where each process receives when it runs alone (``hil plant``, ...); ``hil run`` picks free ports."""
MAVLINK_PORT = 14550  # MAVLink's usual UDP port: the bridge sends there, the stand-in vehicle listens


def address(process: str) -> str:
    """``HOST:PORT`` of a process's default port."""
    return f"{HOST}:{PORTS[process]}"


@dataclass(frozen=True, eq=False)  # eq=False: an option is its definition; two are never "equal"
class Option:
    """One command-line option: argparse's flags and keywords. ``run``: ``hil run`` offers it and
    forwards its value to every process that has it."""

    flags: tuple[str, ...]
    settings: Mapping[str, Any]
    run: bool = False

    @property
    def flag(self) -> str:
        return self.flags[0]

    @property
    def dest(self) -> str:
        """The attribute of the parsed arguments (as argparse names it)."""
        return self.settings.get("dest") or self.flag.lstrip("-").replace("-", "_")

    @property
    def default(self) -> Any:
        return self.settings.get("default", False if self.settings.get("action") == "store_true" else None)

    def add_to(self, parser) -> None:
        parser.add_argument(*self.flags, **self.settings)

    def argv(self, value: Any) -> list[str]:
        """The words that give a process ``value`` for this option: none for the default."""
        if value is None or value == self.default:
            return []
        if isinstance(value, bool):
            return [self.flag if value else f"--no-{self.flag[2:]}"]
        if isinstance(value, list | tuple):
            return [self.flag, *map(str, value)]
        return [self.flag, str(value)]


def option(*flags: str, run: bool = False, **settings: Any) -> Option:
    """An :class:`Option`; its help ends with its default when the help does not already say it."""
    default, text = settings.get("default"), settings.get("help")
    shown = (
        default is not None
        and not isinstance(default, bool)
        and default not in ([], {}, ())
        and "default" not in (text or "")
    )
    if shown:
        value = " ".join(default) if isinstance(default, list | tuple) else "%(default)s"
        settings["help"] = f"{text} (default: {value})" if text else f"default: {value}"
    return Option(tuple(flags), MappingProxyType(settings), run)


def add_options(parser, options: tuple[Option, ...]) -> None:
    for opt in options:
        opt.add_to(parser)


MODES = ("realtime", "lockstep")
PLANT_MODELS = ("second_order", "nine_dof")
OVERRUN_POLICIES = ("catch_up", "skip", "stop")
FAILSAFES = ("hold", "zero")
CONTROLLER_NAMES = tuple(CONTROLLERS)
SMDO_SETTINGS = ("on", "off")
BACKENDS = ("scenario", "bldc", "ideal", "mavlink")
POLL_HELP = {
    "block": "sleep in select",
    "busy": "poll with sched_yield (lockstep speed)",
    "expect": "sleep until --spin-margin-us before the next periodic datagram is due, then poll (real time)",
}

# Options of several processes
SCENARIO = option(
    "--scenario",
    run=True,
    default="demo_realtime",
    help="scenario name (see `hil scenarios`) or path to a .toml file",
)
RATE = option("--rate", run=True, type=float, help="step rate in Hz (default: 1 / the scenario's step_s)")
TIME_SCALE = option(
    "--time-scale",
    run=True,
    type=time_scale,
    default=1.0,
    help="real time: simulated seconds per wall second (1 = real time, 0.5 = half speed, 2 = twice)",
)
DURATION = option("--duration", run=True, type=float, help="override the scenario's duration (s)")
CONTROLLER = option(
    "--controller", run=True, choices=CONTROLLER_NAMES, help="the control law (default: the scenario's first)"
)
SMDO = option(
    "--smdo",
    run=True,
    choices=SMDO_SETTINGS,
    help="the disturbance observer (default: the scenario's first case)",
)
KEY_FILE = option(
    "--key-file", run=True, help="shared key file: HMAC-authenticate every datagram (docs/security.md)"
)
OUT = option("--out", help="run directory for NAME.json, NAME.npz and NAME.log")
RECORDER_ADDRESS = option(
    "--recorder", metavar="HOST:PORT", help="the recorder (copies of every datagram go there)"
)
EXPECT_MARGIN = option(
    "--spin-margin-us", type=float, default=150.0, help="--poll expect: how early polling starts (us)"
)
PEER_TIMEOUT = option(
    "--peer-timeout-ms",
    type=float,
    default=PEER_TIMEOUT_MS,
    help="record an event when the peer stays silent this long (ms of wall time)",
)
EXIT_AFTER = option(
    "--exit-after-s", type=float, default=30.0, help="give up after this long without the peer (s)"
)
VEHICLE = option(
    "--vehicle",
    run=True,
    default="standin",
    help="MAVLink vehicle file (name in hil/vehicles or a path: channel map, limits, trims)",
)
SIGNING_KEY = option(
    "--signing-key", run=True, help="MAVLink 2 signing key file; unsigned messages are then refused"
)


def bind(process: str) -> Option:
    return option("--bind", default=address(process), metavar="HOST:PORT", help="where this process receives")


def peer(flag: str, process: str, what: str) -> Option:
    return option(flag, default=address(process), metavar="HOST:PORT", help=f"where {what} go")


def node_options(poll: tuple[str, ...], recorder: bool = True) -> tuple[Option, ...]:
    """The options every bench process shares: how it waits, where telemetry goes, the key, the run dir."""
    wait = option(
        "--poll",
        choices=poll,
        default=poll[-1] if "expect" in poll else poll[0],
        help="; ".join(f"{k}: {POLL_HELP[k]}" for k in poll),
    )
    return (
        wait,
        *((EXPECT_MARGIN,) if "expect" in poll else ()),
        *((RECORDER_ADDRESS,) if recorder else ()),
        KEY_FILE,
        OUT,
    )


WATCHDOG = option(
    "--watchdog-ms",
    run=True,
    type=float,
    default=PEER_TIMEOUT_MS,
    help="apply the failsafe after this long without a delivered torque (ms of wall time)",
)
PLANT = (
    SCENARIO,
    option(
        "--mode", run=True, choices=MODES, default="realtime", help="real time, or lockstep with the peers"
    ),
    RATE,
    TIME_SCALE,
    DURATION,
    option("--plant-model", run=True, choices=PLANT_MODELS, help="override the scenario's plant"),
    bind("plant"),
    peer("--controller", "controller", "states"),
    option(
        "--notify",
        nargs="*",
        default=[address("controller"), address("bridge")],
        metavar="HOST:PORT",
        help="peers told to stop at the end",
    ),
    option(
        "--overrun-policy", run=True, choices=OVERRUN_POLICIES, default="catch_up", help="after a late step"
    ),
    option("--max-overruns", run=True, type=int, default=1000, help="for --overrun-policy stop"),
    option(
        "--timer", run=True, choices=STRATEGIES, default="spin", help="how the plant waits for a deadline"
    ),
    option(
        "--spin-margin-us",
        type=float,
        default=200.0,
        help="--timer hybrid, spin: how early polling starts (us)",
    ),
    WATCHDOG,
    option("--failsafe", run=True, choices=FAILSAFES, default="hold", help="the torque the watchdog applies"),
    option(
        "--lockstep-timeout-s", type=float, default=1.0, help="lockstep: a step's wait for its torque (s)"
    ),
    option("--resend-s", type=float, default=0.25, help="lockstep: resend the state after this long (s)"),
    option(
        "--peer-dead-s", type=float, default=3.0, help="lockstep: stop after this long without a torque (s)"
    ),
    option("--autostart", action="store_true", help="start without waiting for a START datagram"),
    *node_options(("block", "busy")),
)
CONTROLLER_CLIENT = (
    SCENARIO,
    RATE,
    TIME_SCALE,
    DURATION,
    CONTROLLER,
    SMDO,
    bind("controller"),
    peer("--bridge", "bridge", "commands"),
    PEER_TIMEOUT,
    EXIT_AFTER,
    *node_options(("block", "busy", "expect")),
)
BRIDGE = (
    SCENARIO,
    RATE,
    TIME_SCALE,
    DURATION,
    option(
        "--backend",
        run=True,
        choices=BACKENDS,
        default="scenario",
        help="scenario: its [servo] table (ideal actuator if none); bldc: the BLDC emulator; "
        "ideal: exact (6); mavlink: a vehicle's servos over MAVLink (--device, --vehicle)",
    ),
    option(
        "--device",
        run=True,
        metavar="URL",
        help=f"MAVLink: udpout:/udpin:/tcp:HOST:PORT or /dev/tty* (default udpout:{HOST}:{MAVLINK_PORT}); "
        "hil run: the vehicle's link (the stand-in is then not started)",
    ),
    option("--baud", type=int, default=115200, help="MAVLink serial baud rate"),
    option(
        "--ground-station",
        run=True,
        metavar="URL",
        help="MAVLink: forward the vehicle link to a ground station at URL (e.g. udpout:127.0.0.1:14551) "
        "and its messages to the vehicle",
    ),
    VEHICLE,
    SIGNING_KEY,
    option(
        "--sim-clock",
        action="store_true",
        help="MAVLink, lockstep: send SYSTEM_TIME (simulated time) after each step's commands, for a "
        "vehicle that runs its servos on it (hil fake-vehicle --clock sim); never for a real vehicle",
    ),
    option("--lockstep", action="store_true", help="MAVLink: wait for the servos' feedback of each command"),
    bind("bridge"),
    peer("--plant", "plant", "delivered torques"),
    option(
        "--delay-steps",
        type=int,
        help="hold each command for N steps (lockstep delay; replaces the scenario's)",
    ),
    option("--torque-limit-Nm", type=float, help="clip every commanded torque to +-this (per axis)"),
    PEER_TIMEOUT,
    EXIT_AFTER,
    *node_options(("block", "busy", "expect")),
)
RECORDER = (
    SCENARIO,
    RATE,
    DURATION,
    CONTROLLER,
    SMDO,
    bind("recorder"),
    option("--mcap", default="logs/record.mcap", help="the MCAP file to write"),
    option(
        "--rerun",
        run=True,
        default="auto",
        help="auto (default) | connect[=URL] | serve-web | save=PATH | off",
    ),
    option("--rrd", help="where auto/save writes the .rrd (default: beside the MCAP)"),
    option("--chunk-kb", type=int, default=128, help="MCAP chunk size (kB)"),
    option("--pose-hz", type=float, default=50.0, help="3-D poses in MCAP and Rerun"),
    option("--rerun-hz", type=float, default=100.0, help="live plot rate (the MCAP keeps every step)"),
    option("--nice", type=int, default=10, help="lower the recorder's priority below the loop's"),
    option(
        "--idle",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="SCHED_IDLE: run only on CPU time the bench leaves over (default on)",
    ),
    option("--flush-s", type=float, default=0.1, help="Rerun batch interval (s)"),
    option("--exit-after-s", type=float, default=60.0, help="finish after this long without data (s)"),
    option("--run-dir", help="run directory whose reports give the events at the end"),
    *node_options(("block",), recorder=False),
)
FAKE_VEHICLE = (
    option("--device", default=f"udpin:{HOST}:{MAVLINK_PORT}", help="where the bridge's MAVLink arrives"),
    option("--vehicle", default="standin", help="vehicle file whose [servo] table is the servo model"),
    SIGNING_KEY,
    option(
        "--channel0",
        action="store_true",
        help="this link is channel 0 (USB): unsigned messages are accepted, SETUP_SIGNING is obeyed",
    ),
    option(
        "--vehicle-params",
        action="store_true",
        help="load the vehicle file's SERVOn_* parameters (hil vehicle params) over the stock ones",
    ),
    option("--params", help="a parameter file (NAME,VALUE lines) over the stock ArduPlane values"),
    option("--param", action="append", default=[], metavar="NAME=VALUE", help="one parameter"),
    option(
        "--fault",
        action="append",
        default=[],
        help="--servo-model lag: SERVO:stuck[@T] | SERVO:scale=X[@T] | SERVO:offset=US[@T]",
    ),
    option("--rc", action="append", default=[], help="scripted pilot RC input CH=PWM[@T]"),
    option(
        "--servo-model",
        choices=("none", "lag"),
        default="none",
        help="lag: a modelled servo (lag, slew, --fault) reported as NAMED_VALUE_FLOAT SPOSn; "
        "a stand-in option: ArduPilot reports only its output (SERVO_OUTPUT_RAW)",
    ),
    option(
        "--max-stream-hz", type=float, default=385.0, help="the fastest a stream goes out (SITL at loop 800)"
    ),
    option(
        "--clock",
        choices=("wall", "sim"),
        default="wall",
        help="the main loop's clock: wall, or the simulated time of the bridge's SYSTEM_TIME (lockstep)",
    ),
    option("--duration", type=float, help="stop after this many wall-clock seconds"),
    option("--report", help="write message counts and signing counters here at the end"),
)

PROCESS_OPTIONS: dict[str, tuple[Option, ...]] = {
    "plant": PLANT,
    "controller": CONTROLLER_CLIENT,
    "bridge": BRIDGE,
    "recorder": RECORDER,
    "vehicle": FAKE_VEHICLE,
}
"""Every option of each process the launcher starts, by the launcher's name for the process."""
