"""The command-line options of the bench processes, each defined once, and their default ports.

Each process's ``add_arguments`` adds its group (:data:`PROCESS_OPTIONS`); ``hil run`` offers
every option marked ``run`` under the same name, from the same definition, and hands its value to
each process whose group holds it (:mod:`hil.bench.options`, :func:`hil.bench.launcher._command`).
The groups live here, below the process packages, because the launcher and ``hil`` need them and
``hil/`` imports no process package.
"""

from __future__ import annotations

import argparse
import errno
import math
import socket
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, NoReturn

from hil.config.limits import MAX_DURATION_S, MAX_RATE_HZ
from hil.config.loading import output_problem
from hil.core.controllers import CONTROLLERS
from hil.realtime.timing import PEER_TIMEOUT_MS, START_TIMEOUT_S, time_scale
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


# --- parsing: one-line errors, defaults shown, and the validators of every option ---------------


class HelpFormatter(argparse.HelpFormatter):
    """Each option's help ends with its default, unless it has none or the help already says it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (
            default is None
            or isinstance(default, bool)
            or default is argparse.SUPPRESS
            or (isinstance(default, list | tuple | dict | str) and not default)
            or "default" in text.lower()
            or (not action.option_strings and action.nargs not in ("?", "*"))
        ):
            return text
        shown = " ".join(map(str, default)) if isinstance(default, list | tuple) else "%(default)s"
        return f"{text} (default: {shown})" if text else f"default: {shown}"


class Parser(argparse.ArgumentParser):
    """argparse with every default shown and a usage error in one line:
    ``PROG: OPTION: reason (see `PROG --help`)``, exit 2 (:data:`hil.realtime.health.EXIT_USAGE`).
    Subcommands' parsers are of this class too (argparse makes them of the parent's class)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        message = " ".join(message.removeprefix("argument ").split())  # one line, whatever argparse says
        self.exit(2, f"{self.prog}: {message} (see `{self.prog} --help`)\n")


def number(
    low: float | None = None,
    high: float | None = None,
    *,
    above: bool = False,
    integer: bool = False,
    unit: str = "",
) -> Callable[[str], Any]:
    """An argparse ``type``: a finite number (or integer) ``>= low`` (``> low`` with ``above``) and
    ``<= high``; NaN and infinities are refused everywhere."""
    kind = "an integer" if integer else "a number"
    bounds = [
        f"{'>' if above else '>='} {low:g}" if low is not None else "",
        f"<= {high:g}" if high is not None else "",
    ]
    wanted = f"{kind} {' and '.join(b for b in bounds if b)}".strip() + (f" ({unit})" if unit else "")

    def parse(text: str) -> Any:
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {kind}") from None
        inside = math.isfinite(value) and (
            (low is None or (value > low if above else value >= low)) and (high is None or value <= high)
        )
        if not inside:
            raise argparse.ArgumentTypeError(f"{text!r}: must be {wanted}")
        return value

    parse.__name__ = wanted
    return parse


POSITIVE = number(0, above=True)
NON_NEGATIVE = number(0)
COUNT = number(1, integer=True)
NON_NEGATIVE_INT = number(0, integer=True)
SECONDS = number(0, MAX_DURATION_S, above=True, unit="s; at most an hour, hil/config/limits.py")
RATE_HZ = number(0, MAX_RATE_HZ, above=True, unit="Hz")


def _host_port(text: str, lowest_port: int) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not lowest_port <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not HOST:PORT (a port from {lowest_port} to 65535)")
    return host, int(port)


def scenario_name(text: str) -> str:
    """An argparse ``type``: a scenario that loads (:func:`hil.config.scenario.load_scenario`); its
    error names the file, the field and the reason."""
    from hil.config.loading import ConfigError
    from hil.config.scenario import load_scenario

    try:
        load_scenario(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def peer_address(text: str) -> str:
    """An argparse ``type``: ``HOST:PORT`` of a peer (port 1 to 65535)."""
    _host_port(text, 1)
    return text


def bind_address(text: str) -> str:
    """An argparse ``type``: ``HOST:PORT`` this process can bind (port 0: any free port). It is
    bound and released here, so that a port in use is a usage error before the process starts."""
    host, port = _host_port(text, 0)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.bind((host, port))
        except OSError as exc:
            reason = "in use by another process" if exc.errno == errno.EADDRINUSE else exc.strerror or exc
            raise argparse.ArgumentTypeError(f"{text}: cannot bind UDP port {port}: {reason}") from None
    return text


def tcp_bind_address(text: str) -> str:
    """An argparse ``type``: ``HOST:PORT`` (port 1 to 65535) a TCP server of this process can listen
    on, bound and released here (the Foxglove live view's WebSocket server)."""
    host, port = _host_port(text, 1)
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError as exc:
            reason = "in use by another process" if exc.errno == errno.EADDRINUSE else exc.strerror or exc
            raise argparse.ArgumentTypeError(f"{text}: cannot listen on TCP port {port}: {reason}") from None
    return text


def key_file(text: str) -> str:
    """An argparse ``type``: a readable, non-empty key file (:func:`hil.io.keys.read_key`)."""
    from hil.io.keys import read_key

    try:
        read_key(text)
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"{text}: cannot read the key file: {exc.strerror or exc}") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise argparse.ArgumentTypeError(f"{text}: not a key file: {exc}") from None
    return text


def output_file(text: str) -> str:
    """An argparse ``type``: a file this process can write (its directory may not exist yet)."""
    problem = output_problem(text)
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return text


def output_dir(text: str) -> str:
    """An argparse ``type``: a directory this process can create or write in."""
    problem = output_problem(text, directory=True)
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return text


MCAP_MAGIC = b"\x89MCAP0\r\n"  # the first 8 bytes of every MCAP file (the MCAP specification)


def mcap_file(text: str) -> str:
    """An argparse ``type``: an existing, readable MCAP file (its first bytes are MCAP's magic)."""
    try:
        with open(text, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"{text}: {exc.strerror or exc}") from None
    if head != MCAP_MAGIC:
        raise argparse.ArgumentTypeError(
            f"{text}: not an MCAP file (it does not start with MCAP's magic bytes)"
        )
    return text


RERUN_SINKS = "auto | connect[=URL] | serve-web[=HOST] | save=PATH | off"


def sink_problem(mode: str) -> str | None:
    """Why the Rerun sink ``mode`` (``--rerun``; ``hil replay --connect``) cannot work here, or
    ``None``: an unknown form, ``connect`` to a URL where no viewer listens, ``save`` to a place
    that cannot be written. Checked before anything starts."""
    import re

    from hil.io.viewer import DEFAULT_URL, viewer_listening

    kind, sep, value = mode.partition("=")
    if mode in ("auto", "off", "save", "serve-web") or (kind == "serve-web" and value):
        return None
    if kind == "connect":
        url = value or DEFAULT_URL
        found = re.fullmatch(r"rerun(\+https?)?://([^/:]+):(\d+)(/.*)?", url)
        if not found or not 0 < int(found.group(3)) < 65536:
            return f"{url!r} is not a Rerun URL (rerun+http://HOST:PORT/proxy)"
        host, port = found.group(2), int(found.group(3))
        if not viewer_listening(host, port):
            return f"no Rerun viewer listens at {host}:{port} (start one with `rerun`, or use save=PATH)"
        return None
    if kind == "save" and value:
        return output_problem(value)
    return f"{mode!r} is not a Rerun sink: {RERUN_SINKS}"


def rerun_sink(text: str) -> str:
    """An argparse ``type``: a Rerun sink that can work here (:func:`sink_problem`)."""
    problem = sink_problem(text)
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return text


DASK_SCHEMES = ("tcp", "tls", "ws", "wss", "ucx", "inproc")


def scheduler_address(text: str) -> str:
    """An argparse ``type``: a Dask scheduler address, ``[tcp://]HOST:PORT`` (or tls, ws, wss, ucx)."""
    scheme, sep, rest = text.partition("://")
    if not sep:
        scheme, rest = "tcp", text
    if scheme not in DASK_SCHEMES:
        raise argparse.ArgumentTypeError(
            f"{text!r}: unknown scheme {scheme!r} (a Dask address is tcp://HOST:PORT; "
            f"or {', '.join(DASK_SCHEMES[1:])})"
        )
    if scheme != "inproc":
        try:
            _host_port(rest.rstrip("/"), 1)
        except argparse.ArgumentTypeError:
            raise argparse.ArgumentTypeError(
                f"{text!r} is not a Dask scheduler address (tcp://HOST:PORT)"
            ) from None
    return text


MODES = ("realtime", "lockstep")
PLANT_MODELS = ("second_order", "nine_dof")
OVERRUN_POLICIES = ("catch_up", "skip", "stop")
FAILSAFES = ("hold", "zero")
CONTROLLER_NAMES = tuple(CONTROLLERS)
SMDO_SETTINGS = ("on", "off")
BACKENDS = ("scenario", "bldc", "ideal", "mavlink")
POLL_HELP = {
    "block": "sleep in select",
    "busy": "poll with sched_yield",
    "spin": "poll for 50 us, then sleep in select",
    "expect": "sleep until --spin-margin-us before the next periodic datagram is due, then poll (real time)",
}

# Options of several processes
SCENARIO = option(
    "--scenario",
    run=True,
    type=scenario_name,
    default="demo_realtime",
    help="scenario name (see `hil scenarios`) or path to a .toml file",
)
RATE = option("--rate", run=True, type=RATE_HZ, help="step rate in Hz (default: 1 / the scenario's step_s)")
TIME_SCALE = option(
    "--time-scale",
    run=True,
    type=time_scale,
    default=1.0,
    help="real time: simulated seconds per wall second (1 = real time, 0.5 = half speed, 2 = twice)",
)
DURATION = option("--duration", run=True, type=SECONDS, help="override the scenario's duration (s)")
CONTROLLER = option(
    "--controller",
    run=True,
    help="the control law: fpbsmc, smc, bsmc, pbc, a user's package.module:ClassName, a registered name "
    "or the scenario's [controller] name (docs/controllers.md; default: the scenario's first)",
)
ACTUATION = option(
    "--actuation",
    run=True,
    choices=("ideal", "limited", "brakes"),
    help="what the plant makes of the delivered torque (hil/core/actuation.py): ideal, the torque; limited, "
    "clipped and slewed; brakes, allocated to the parameter set's brakes and made by the canopy. The plant "
    "applies it and reports the applied torque in each STATE, which the law and the SMDO then use "
    "(default: the scenario's [actuator] kind)",
)


def actuation_scenario(scenario: Any, kind: str | None) -> Any:
    """``scenario`` under ``--actuation kind`` (unchanged for ``None``); :class:`OptionError` when the
    actuation needs a brake chain that the scenario's parameter set does not have, or when the
    scenario's ``[actuator]`` sets limits that ``kind`` does not use."""
    if kind is None:
        return scenario
    from hil.config.loading import OptionError
    from hil.config.parameters import load_parameter_set

    if kind != "ideal" and load_parameter_set(scenario.plant.parameter_set).brakes is None:
        raise OptionError(
            "--actuation",
            f"{kind!r} needs a [brakes] chain in parameter set {scenario.plant.parameter_set!r} "
            f"(scenario {scenario.scenario.name}), which has none",
        )
    unused = [
        name
        for name in ("torque_limit_Nm", "torque_rate_Nm_s")
        if kind != "limited" and getattr(scenario.actuator, name) is not None
    ]
    if unused:  # the scenario's own limits would be dropped without a word
        raise OptionError(
            "--actuation",
            f"{kind!r}: scenario {scenario.scenario.name}'s [actuator] sets {', '.join(unused)}, which "
            f"{kind!r} does not use (use --actuation limited, or remove them)",
        )
    return scenario.with_actuation(kind)


SMDO = option(
    "--smdo",
    run=True,
    choices=SMDO_SETTINGS,
    help="the disturbance observer (default: the scenario's first case)",
)
KEY_FILE = option(
    "--key-file",
    run=True,
    type=key_file,
    help="shared key file: HMAC-authenticate every datagram (docs/security.md)",
)
OUT = option("--out", type=output_dir, help="run directory for NAME.json, NAME.npz and NAME.log")
RECORDER_ADDRESS = option(
    "--recorder",
    type=peer_address,
    metavar="HOST:PORT",
    help="the recorder (copies of every datagram go there)",
)
EXPECT_MARGIN = option(
    "--spin-margin-us", type=NON_NEGATIVE, default=150.0, help="--poll expect: how early polling starts (us)"
)
PEER_TIMEOUT = option(
    "--peer-timeout-ms",
    type=POSITIVE,
    default=PEER_TIMEOUT_MS,
    help="record an event when the peer stays silent this long (ms of wall time)",
)
EXIT_AFTER = option(
    "--exit-after-s", type=POSITIVE, default=30.0, help="give up after this long without the peer (s)"
)
START_TIMEOUT = option(
    "--start-timeout-s",
    type=POSITIVE,
    default=START_TIMEOUT_S,
    help="give up after this long without a first datagram (s): the others may still be starting",
)
VEHICLE = option(
    "--vehicle",
    run=True,
    default="standin",
    help="MAVLink vehicle file (name in hil/vehicles or a path: channel map, limits, trims)",
)


def mavlink_device(text: str) -> str:
    """``--device``: a MAVLink link pymavlink opens: ``udpin:``/``udpout:``/``udp:``/``tcp:``/``tcpin:``
    ``HOST:PORT`` (port 1-65535), or a serial device path (argparse type)."""
    import argparse
    import os

    kind, _, rest = text.partition(":")
    if kind in ("udpin", "udpout", "udp", "udpbcast", "tcp", "tcpin"):
        host, _, port = rest.rpartition(":")
        if not host or not port.isdigit() or not 1 <= int(port) <= 65535:
            raise argparse.ArgumentTypeError(
                f"{text!r}: a {kind}: link is {kind}:HOST:PORT with a port 1-65535"
            )
        return text
    if text.startswith("/") or text.upper().startswith("COM"):
        if text.startswith("/") and not os.path.exists(text):
            raise argparse.ArgumentTypeError(f"{text!r}: no such serial device")
        return text
    raise argparse.ArgumentTypeError(
        f"{text!r}: not a MAVLink link (udpin:/udpout:/tcp:HOST:PORT, or a serial device such as "
        "/dev/ttyACM0)"
    )


SIGNING_KEY = option(
    "--signing-key",
    run=True,
    type=key_file,
    help="MAVLink 2 signing key file; unsigned messages are then refused",
)


CONTROL_FROM = option(
    "--control-from",
    nargs="+",
    metavar="HOST:PORT",
    help="accept CONTROL (pause, reset, stop...) only from these addresses, unless authenticated with "
    "--key-file; others are rejected (control_sender). Default: from anyone. hil run sets it: the "
    "launcher's address for the plant and the recorder, the plant's and the launcher's for the controller "
    "and the bridge",
)


def bind(process: str) -> Option:
    return option(
        "--bind",
        type=bind_address,
        default=address(process),
        metavar="HOST:PORT",
        help="where this process receives",
    )


def peer(flag: str, process: str, what: str) -> Option:
    return option(
        flag, type=peer_address, default=address(process), metavar="HOST:PORT", help=f"where {what} go"
    )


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
        CONTROL_FROM,
        KEY_FILE,
        OUT,
    )


WATCHDOG = option(
    "--watchdog-ms",
    run=True,
    type=POSITIVE,
    default=PEER_TIMEOUT_MS,
    help="apply the failsafe after this long without a delivered torque (ms of wall time)",
)
TORQUE_LIMIT = option(
    "--torque-limit-Nm",
    run=True,
    type=POSITIVE,
    help="the actuator's command limit per axis: the bridge clips every commanded torque to it, the "
    "plant refuses a delivered torque beyond what the chain can then deliver (docs/integrity.md; "
    "default: the scenario's torque_limit_Nm, capped at 1e8)",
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
    ACTUATION,
    bind("plant"),
    peer("--controller", "controller", "states"),
    option(
        "--notify",
        nargs="*",
        type=peer_address,
        default=[address("controller"), address("bridge")],
        metavar="HOST:PORT",
        help="peers told to stop at the end",
    ),
    option(
        "--overrun-policy", run=True, choices=OVERRUN_POLICIES, default="catch_up", help="after a late step"
    ),
    option("--max-overruns", run=True, type=COUNT, default=1000, help="for --overrun-policy stop"),
    option(
        "--timer", run=True, choices=STRATEGIES, default="spin", help="how the plant waits for a deadline"
    ),
    option(
        "--spin-margin-us",
        type=NON_NEGATIVE,
        default=200.0,
        help="--timer hybrid, spin: how early polling starts (us)",
    ),
    WATCHDOG,
    option("--failsafe", run=True, choices=FAILSAFES, default="hold", help="the torque the watchdog applies"),
    option(
        "--failsafe-limit-ms",
        run=True,
        type=POSITIVE,
        default=500.0,
        help="a failsafe stretch longer than this (ms of simulated time) fails the run's verdict",
    ),
    TORQUE_LIMIT,
    option(
        "--lockstep-timeout-s", type=POSITIVE, default=1.0, help="lockstep: a step's wait for its torque (s)"
    ),
    option("--resend-s", type=POSITIVE, default=0.25, help="lockstep: resend the state after this long (s)"),
    option(
        "--peer-dead-s",
        type=POSITIVE,
        default=3.0,
        help="lockstep: stop after this long without a torque (s)",
    ),
    option("--autostart", action="store_true", help="start without waiting for a START datagram"),
    *node_options(("block", "busy", "spin")),
)
LAW_BUDGET = option(
    "--law-budget-us",
    run=True,
    type=POSITIVE,
    help="the control law's budget per step, in CPU time (us): a step over it is a law_overrun "
    "(default: half the wall period of a step)",
)
CONTROLLER_CLIENT = (
    SCENARIO,
    RATE,
    TIME_SCALE,
    DURATION,
    CONTROLLER,
    SMDO,
    ACTUATION,
    LAW_BUDGET,
    bind("controller"),
    peer("--bridge", "bridge", "commands"),
    PEER_TIMEOUT,
    EXIT_AFTER,
    START_TIMEOUT,
    *node_options(("block", "busy", "spin", "expect")),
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
        type=mavlink_device,
        metavar="URL",
        help=f"MAVLink: udpout:/udpin:/tcp:HOST:PORT or /dev/tty* (default udpout:{HOST}:{MAVLINK_PORT}); "
        "hil run: the vehicle's link (the stand-in is then not started)",
    ),
    option("--baud", type=COUNT, default=115200, help="MAVLink serial baud rate"),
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
        type=NON_NEGATIVE_INT,
        help="hold each command for N steps (lockstep delay; replaces the scenario's)",
    ),
    TORQUE_LIMIT,
    PEER_TIMEOUT,
    EXIT_AFTER,
    START_TIMEOUT,
    *node_options(("block", "busy", "spin", "expect")),
)
RECORDER = (
    SCENARIO,
    RATE,
    DURATION,
    CONTROLLER,
    SMDO,
    bind("recorder"),
    option("--mcap", type=output_file, default="logs/record.mcap", help="the MCAP file to write"),
    option(
        "--rerun",
        run=True,
        type=rerun_sink,
        default="auto",
        help="the live view: auto (a viewer on 127.0.0.1:9876 if one listens, else an .rrd) | connect[=URL] "
        "| serve-web[=HOST] (a web viewer on HOST, default 127.0.0.1, until Ctrl-C) | save=PATH | off "
        "(checked before the run starts)",
    ),
    option("--rrd", type=output_file, help="where auto/save writes the .rrd (default: beside the MCAP)"),
    option(
        "--foxglove",
        run=True,
        nargs="?",
        type=tcp_bind_address,
        const="127.0.0.1:8765",
        metavar="HOST:PORT",
        help="a live Foxglove view: a foxglove-sdk WebSocket server (127.0.0.1:8765 if no address is "
        "given; default: none)",
    ),
    option("--chunk-kb", type=COUNT, default=128, help="MCAP chunk size (kB)"),
    option("--pose-hz", type=POSITIVE, default=50.0, help="3-D poses in MCAP and Rerun"),
    option("--rerun-hz", type=POSITIVE, default=100.0, help="live plot rate (the MCAP keeps every step)"),
    option(
        "--nice",
        type=number(0, 19, integer=True),
        default=10,
        help="lower the recorder's priority below the loop's",
    ),
    option(
        "--idle",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="SCHED_IDLE: run only on CPU time the bench leaves over (default on)",
    ),
    option("--flush-s", type=POSITIVE, default=0.1, help="Rerun batch interval (s)"),
    option("--exit-after-s", type=POSITIVE, default=60.0, help="finish after this long without data (s)"),
    START_TIMEOUT,
    option("--run-dir", type=output_dir, help="run directory whose reports give the events at the end"),
    *node_options(("block",), recorder=False),
)
FAKE_VEHICLE = (
    option(
        "--device",
        type=mavlink_device,
        default=f"udpin:{HOST}:{MAVLINK_PORT}",
        help="where the bridge's MAVLink arrives",
    ),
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
    option("--duration", type=POSITIVE, help="stop after this many wall-clock seconds"),
    option("--report", type=output_file, help="write message counts and signing counters here at the end"),
)

PROCESS_OPTIONS: dict[str, tuple[Option, ...]] = {
    "plant": PLANT,
    "controller": CONTROLLER_CLIENT,
    "bridge": BRIDGE,
    "recorder": RECORDER,
    "vehicle": FAKE_VEHICLE,
}
"""Every option of each process the launcher starts, by the launcher's name for the process."""
