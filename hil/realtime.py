"""Wall-clock scheduling and the UDP endpoint shared by the bench processes.

**Absolute schedule.** Step ``k`` is due at ``t0 + k h`` on the monotonic clock. Waiting never
accumulates drift, because each deadline is computed from ``t0``, never from the previous wake-up.
Three wait strategies (ANCHORS "Real-time plant and controller over UDP"; measured here by the
``timers`` case of ``bench/bench_realtime.py``):

- ``sleep``: ``select`` with a timeout to the deadline (the kernel's timer slack decides);
- ``spin`` (default, measured best here): busy-poll the socket until the deadline (one core);
- ``hybrid``: ``select`` until ``spin_margin`` before the deadline, then busy-poll.

While waiting, the socket is watched: datagrams are handled the moment they arrive. That lets
the plant timestamp a delivered torque precisely (loop latency) without a second thread.
"""

from __future__ import annotations

import json
import logging
import os
import select
import socket
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path

import numpy as np

from hil.protocol import LinkStats, MessageType, encode

STRATEGIES = ("hybrid", "sleep", "spin")

STALL_MS = 10.0
"""A stall of the loop this long is enough to leave the bound: a constant delay of 10 ms already
makes the FPBSMC diverge (docs/latency.md). The bench's summary and ``hil host-check`` say when
there was one, so that tracking figures are not read as the controller's."""


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` -> ``(host, port)``; a clear error otherwise."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"address {text!r} is not HOST:PORT")
    return host, int(port)


def percentiles(samples: np.ndarray, keys=("p50", "p99", "p999", "max")) -> dict[str, float | None]:
    """Percentiles of a sample (same unit in, same unit out); ``None`` when there are no samples."""
    samples = np.asarray(samples, dtype=float)
    samples = samples[np.isfinite(samples)]
    if samples.size == 0:
        return dict.fromkeys(keys)
    table = {"p50": 50.0, "p90": 90.0, "p99": 99.0, "p999": 99.9}
    out = {}
    for key in keys:
        out[key] = float(samples.max()) if key == "max" else float(np.percentile(samples, table[key]))
    return out


class PeriodicArrival:
    """Predicts when the next datagram of a periodic sender arrives, from its step numbers.

    The phase ``arrival - step h`` is tracked by its minimum (the arrivals that were not delayed
    by this process's own wake-up); a jump of more than ``reset_ns`` (the sender paused or
    restarted) starts it afresh. ``expected(step)`` is the earliest arrival of that step.
    """

    def __init__(self, period_ns: int, reset_ns: int = 5_000_000) -> None:
        self.period_ns, self.reset_ns = period_ns, reset_ns
        self.phase: int | None = None
        self.last_step = -1

    def observe(self, step: int, arrival_ns: int) -> None:
        phase = arrival_ns - step * self.period_ns
        if self.phase is None or phase < self.phase or phase - self.phase > self.reset_ns:
            self.phase = phase
        self.last_step = step

    def expected(self) -> int | None:
        if self.phase is None:
            return None
        return self.phase + (self.last_step + 1) * self.period_ns


class Endpoint:
    """One bound UDP socket with its receive counters and a sequence number per destination."""

    def __init__(
        self,
        bind: tuple[str, int],
        name: str,
        warn=print,
        busy_poll: bool = False,
        key: bytes | None = None,
        rate_limit_pps: float = 20000.0,
    ) -> None:
        self.name = name
        self.key = key
        # Per-source token bucket: a flood from one address is dropped before it is decoded, so it
        # cannot starve the loop. 20,000/s with a burst of 2,000 is 20 times a 1 kHz peer's rate.
        self.rate_limit_pps = rate_limit_pps
        self._buckets: dict = {}
        self.rate_limited = 0
        # busy_poll: wait for datagrams by polling with sched_yield instead of sleeping in select.
        # Costs a core while waiting, saves the wake-up of a halted vCPU (lockstep speed).
        self.busy_poll = busy_poll
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.sock.bind(bind)
        self.sock.setblocking(False)
        self.address = self.sock.getsockname()
        if self.address[0] not in ("127.0.0.1", "localhost") and key is None:
            warn(f"{name}: bound to {self.address[0]}, not loopback, without a key: anyone on that network "
                 "can send it datagrams (use --key-file)")  # fmt: skip
        self.stats: dict[str, LinkStats] = {}
        self.sent: dict[str, int] = {}
        self.copy_to: tuple[str, int] | None = None  # the recorder: gets a copy of every datagram
        self.telemetry_errors = 0
        self._seq: dict[str, int] = {}
        self.on_peer: Callable[[str, dict], None] | None = None  # first contact of a source (LinkStats)

    def link(self, name: str) -> LinkStats:
        if name not in self.stats:
            self.stats[name] = LinkStats(name, key=self.key, on_peer=self.on_peer)
        return self.stats[name]

    def _allowed(self, source) -> bool:
        now = time.monotonic()
        tokens, last = self._buckets.get(source, (2000.0, now))
        tokens = min(2000.0, tokens + (now - last) * self.rate_limit_pps)
        if tokens < 1.0:
            self._buckets[source] = (tokens, now)
            self.rate_limited += 1
            return False
        self._buckets[source] = (tokens - 1.0, now)
        return True

    def send(self, link: str, address, kind: MessageType, step: int, sim_time_ns: int, **payload) -> int:
        seq = self._seq.get(link, 0)
        self._seq[link] = seq + 1
        data = encode(kind, seq, step, sim_time_ns, key=self.key, **payload)
        try:
            self.sock.sendto(data, address)
            self.sent[link] = self.sent.get(link, 0) + 1
        except OSError:
            pass  # a full buffer or an unreachable peer must not stop the loop
        if self.copy_to is not None and kind != MessageType.CONTROL:
            self.copy(data)
        return seq

    def copy(self, data: bytes) -> None:
        """Send ``data`` to the recorder; never blocks, never raises (counted instead)."""
        try:
            self.sock.sendto(data, self.copy_to)
        except OSError:
            self.telemetry_errors += 1

    def telemetry(self, kind: MessageType, step: int, sim_time_ns: int, values) -> None:
        if self.copy_to is not None:
            seq = self._seq.get("telemetry", 0)
            self._seq["telemetry"] = seq + 1
            self.copy(encode(kind, seq, step, sim_time_ns, values=values, key=self.key))

    def receive_all(self, handle: Callable[[bytes, tuple], None]) -> int:
        """Hand every pending datagram to ``handle``; return how many there were."""
        count = 0
        while True:
            try:
                data, source = self.sock.recvfrom(4096)
            except (BlockingIOError, InterruptedError):
                return count
            except OSError:
                return count  # e.g. ICMP port unreachable surfaced on Linux
            count += 1
            if self._allowed(source):
                handle(data, source)

    def wait_readable(self, timeout_s: float) -> bool:
        if timeout_s <= 0:
            return False
        if self.busy_poll:
            end = time.monotonic() + timeout_s
            sock = [self.sock]
            while True:
                readable, _, _ = select.select(sock, [], [], 0)
                if readable:
                    return True
                if time.monotonic() > end:
                    return False
                os.sched_yield()
        readable, _, _ = select.select([self.sock], [], [], timeout_s)
        return bool(readable)

    def wait_expected(self, expected_ns: int, margin_ns: int, timeout_s: float) -> bool:
        """Wait for a datagram expected at ``expected_ns`` (monotonic): sleep in ``select`` until
        ``margin_ns`` before it, then busy-poll (with ``sched_yield``) until one arrives or the
        expected time is a margin past, then sleep again up to ``timeout_s``.

        A periodic peer's datagram then finds this process awake, without the wake-up of a halted
        vCPU, at the cost of about ``2 margin / period`` of a core."""
        now = time.monotonic_ns()
        early = expected_ns - margin_ns - now
        if early > 0 and self._select(early / 1e9):
            return True
        end = expected_ns + margin_ns
        sock = [self.sock]
        while time.monotonic_ns() < end:
            readable, _, _ = select.select(sock, [], [], 0)
            if readable:
                return True
            os.sched_yield()
        return self._select(timeout_s)

    def _select(self, timeout_s: float) -> bool:
        readable, _, _ = select.select([self.sock], [], [], timeout_s)
        return bool(readable)

    def wait_until(
        self, deadline_ns: int, handle: Callable[[bytes, tuple], None], strategy: str, spin_margin_ns: int
    ) -> None:
        """Wait for ``deadline_ns`` (monotonic) while handling datagrams as they arrive."""
        clock = time.monotonic_ns
        if strategy != "spin":
            margin = 0 if strategy == "sleep" else spin_margin_ns
            while True:
                remaining = deadline_ns - margin - clock()
                if remaining <= 0:
                    break
                if self.wait_readable(remaining / 1e9):
                    self.receive_all(handle)
        while clock() < deadline_ns:
            self.receive_all(handle)
        self.receive_all(handle)

    def close(self) -> None:
        self.sock.close()


class RowLog:
    """Per-step rows of float64 written to a file as they come, read back once at the end.

    Keeps a long run's memory flat: 10 minutes at 1 kHz are 600,000 rows, which would otherwise
    stay in memory in every process. ``names`` are ``(name, width)`` pairs; ``read()`` returns
    one array per name.
    """

    def __init__(self, path: Path, names: list[tuple[str, int]]) -> None:
        self.path = Path(path)
        self.names = names
        self.width = sum(w for _, w in names)
        # 64 kB buffer: each flush is a small copy into the page cache (about 0.25 s of plant rows),
        # never a long write on the real-time path
        self.file = open(self.path, "wb", buffering=1 << 16)  # noqa: SIM115  (closed in read)
        self.rows = 0

    def append(self, *parts) -> None:
        row = np.concatenate([np.ravel(np.asarray(p, dtype="<f8")) for p in parts])
        self.file.write(row.tobytes())
        self.rows += 1

    def read(self) -> dict[str, np.ndarray]:
        self.file.close()
        data = np.fromfile(self.path, dtype="<f8").reshape(-1, self.width)
        self.path.unlink(missing_ok=True)
        out, col = {}, 0
        for name, width in self.names:
            block = data[:, col : col + width]
            out[name] = block[:, 0] if width == 1 else block
            col += width
        return out


def row_log(out: Path | None, name: str, names: list[tuple[str, int]]) -> RowLog:
    """A :class:`RowLog` in the run directory, or in a temporary file when there is none."""
    import tempfile  # noqa: PLC0415

    directory = out if out is not None else Path(tempfile.mkdtemp(prefix="hil-"))
    return RowLog(directory / f".{name}.rows", names)


def rss_mb() -> float:
    """Resident memory of this process (MB), from /proc."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 1e6
    except (OSError, ValueError, IndexError):
        return float("nan")


def link_summary(receiver: LinkStats | None) -> dict:
    """A link's counters as its receiver saw them (the launcher adds the sender's ``sent``)."""
    return receiver.as_dict() if receiver is not None else LinkStats("none").as_dict()


class Node:
    """What every bench process shares: a run directory, a log file, a JSON report at exit.

    ``run_guarded(main)`` runs ``main`` and, whatever happens (including an exception), writes
    ``DIR/NAME.json`` with ``ok``, ``error`` and the node's report, and logs the traceback to
    ``DIR/NAME.log``. A process that dies therefore leaves a readable log.
    """

    def __init__(self, name: str, out_dir: str | Path | None) -> None:
        self.name = name
        self.out = Path(out_dir) if out_dir else None
        self.log = logging.getLogger(f"hil.{name}")
        self.log.setLevel(logging.INFO)
        self.log.handlers.clear()
        stream = logging.StreamHandler(sys.stderr)
        stream.setFormatter(logging.Formatter(f"{name}: %(message)s"))
        self.log.addHandler(stream)
        if self.out:
            self.out.mkdir(parents=True, exist_ok=True)
            handler = logging.FileHandler(self.out / f"{name}.log", mode="w")
            handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
            self.log.addHandler(handler)
        self.report: dict = {"name": name, "pid": os.getpid()}
        self.events: list[dict] = []

    def event(self, kind: str, sim_time_s: float, **detail) -> None:
        record = {"kind": kind, "sim_time_s": sim_time_s, "wall_time_ns": time.time_ns(), **detail}
        self.events.append(record)
        self.log.warning("event %s at t=%.3f s %s", kind, sim_time_s, detail or "")

    def ready(self, address) -> None:
        """Tell a launcher this node is bound and built (one line on stdout)."""
        self.report["rss_mb_at_ready"] = rss_mb()
        print(f"READY {self.name} {address[0]}:{address[1]}", flush=True)

    def save_arrays(self, **arrays) -> None:
        if self.out:
            np.savez(self.out / f"{self.name}.npz", **arrays)

    def run_guarded(self, main: Callable[[], int]) -> int:
        code = 1
        try:
            code = main()
            self.report["ok"] = code == 0
        except KeyboardInterrupt:
            self.report["ok"] = False
            self.report["error"] = "interrupted"
        except Exception as exc:  # noqa: BLE001  (any failure must leave a report)
            self.report["ok"] = False
            self.report["error"] = f"{type(exc).__name__}: {exc}"
            self.log.error("failed:\n%s", traceback.format_exc())
        finally:
            self.report["rss_mb_at_end"] = rss_mb()
            self.report["events"] = self.events
            if self.out:
                (self.out / f"{self.name}.json").write_text(json.dumps(self.report, indent=2, default=float))
        return code if self.report.get("ok") else (code or 1)


POLL_HELP = {
    "block": "sleep in select",
    "busy": "poll with sched_yield (lockstep speed)",
    "expect": "sleep until --spin-margin-us before the next periodic datagram is due, then poll (real time)",
}


def add_node_arguments(p, poll: tuple[str, ...] = ("block", "busy", "expect"), recorder: bool = True) -> None:
    """The arguments every bench process shares: how it waits, where telemetry goes, the key, the run dir."""
    p.add_argument("--poll", choices=poll, default=poll[-1] if "expect" in poll else poll[0],
                   help="; ".join(f"{k}: {POLL_HELP[k]}" for k in poll))  # fmt: skip
    if "expect" in poll:
        p.add_argument("--spin-margin-us", type=float, default=150.0)
    if recorder:
        p.add_argument("--recorder", help="HOST:PORT of the recorder (copies of every datagram go there)")
    p.add_argument("--key-file", help="shared key file: HMAC-authenticate every datagram (docs/security.md)")
    p.add_argument("--out", help="run directory for NAME.json, NAME.npz and NAME.log")


def run_node(name: str, prog: str, description: str, add_arguments, factory, argv=None) -> int:
    """Parse the arguments, build the process object inside the node's guard, run it."""
    import argparse  # noqa: PLC0415

    parser = argparse.ArgumentParser(prog=prog, description=description)
    add_arguments(parser)
    args = parser.parse_args(argv)
    node = Node(name, args.out)
    return node.run_guarded(lambda: factory(args, node).main())


class PeriodicReceiver:
    """Mixin of the controller and the bridge: wait for the next datagram of a periodic sender.

    Needs ``self.endpoint``, ``self.arrivals`` (:class:`PeriodicArrival`) and ``self.args``
    (``--poll``, ``--spin-margin-us``).
    """

    def waiter(self, deadline: float | None = None) -> bool:
        """Wait for the next datagram (see ``--poll``); True when one is readable. Never past
        ``deadline`` (monotonic s), the moment the peer would count as silent: its silence is
        then noticed at the timeout itself, not up to one 20 ms wait later."""
        limit = 0.02
        if deadline is not None:
            limit = min(limit, max(0.0, deadline - time.monotonic()) + 1e-4)
        expected = self.arrivals.expected()
        if self.args.poll == "expect" and expected is not None:
            margin = int(self.args.spin_margin_us * 1000)
            return self.endpoint.wait_expected(expected, margin, limit)
        return self.endpoint.wait_readable(limit)


def node_endpoint(args, name: str, node: Node, **kw) -> Endpoint:
    """The process's bound endpoint from its shared arguments: bind, poll, key, recorder copies."""
    from hil.keys import read_key  # noqa: PLC0415

    endpoint = Endpoint(
        parse_address(args.bind),
        name,
        warn=node.log.warning,
        busy_poll=getattr(args, "poll", "block") == "busy",
        key=read_key(args.key_file) if args.key_file else None,
        **kw,
    )
    if getattr(args, "recorder", None):
        endpoint.copy_to = parse_address(args.recorder)
    endpoint.on_peer = lambda kind, info: node.event(kind, info.pop("sim_time_s"), **info)
    return endpoint


PEER_TIMEOUT_MS = 100.0  # the controller's and the bridge's --peer-timeout-ms by default
MIN_TIMEOUT_STEPS = 5  # a silence timeout must span this many wall periods, or every stall fires it


def time_scale(text: str) -> float:
    """``--time-scale``: simulated seconds per wall-clock second in real time (argparse type)."""
    import argparse  # noqa: PLC0415

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not np.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(
            f"{text!r}: the time scale must be a positive number (1 = real time)"
        )
    return value


def add_time_scale_argument(p) -> None:
    """``--time-scale`` for every process and for ``hil run``."""
    p.add_argument(
        "--time-scale",
        type=time_scale,
        default=1.0,
        help="real time: simulated seconds per wall second (1 = real time, 0.5 = half speed, 2 = twice)",
    )


def check_time_scale(
    scale: float, step_s: float, timeouts_ms: dict[str, float], mode: str = "realtime", mavlink: bool = False
) -> None:
    """Refuse a time scale that cannot work; ``ValueError`` with the reason.

    A time scale paces real time: it is refused in lockstep, and with MAVLink servos, which move in
    wall time. At scale ``s`` a step of ``h`` lasts ``h / s`` of wall time; the watchdog and the
    peers' silence timeouts count wall time, so each (``timeouts_ms``: its option and value) must
    span :data:`MIN_TIMEOUT_STEPS` periods. The error then names the smallest scale that works.
    The launcher checks before anything starts, and each process checks its own.
    """
    if scale == 1.0:
        return
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"--time-scale {scale}: the time scale must be a positive number (1 = real time)")
    if mode != "realtime":
        raise ValueError(
            f"--time-scale {scale:g}: a time scale paces real time, not lockstep "
            "(lockstep runs as fast as the loop answers)"
        )
    if mavlink:
        raise ValueError(
            f"--time-scale {scale:g}: servos over MAVLink move in wall time; the scale must be 1"
        )
    period_ms = step_s / scale * 1e3
    name, shortest = min(timeouts_ms.items(), key=lambda item: item[1])
    if MIN_TIMEOUT_STEPS * period_ms > shortest:
        least = MIN_TIMEOUT_STEPS * step_s * 1e3 / shortest
        raise ValueError(
            f"--time-scale {scale:g}: a step of {step_s * 1e3:g} ms then lasts {period_ms:g} ms of wall "
            f"time, and {name} ({shortest:g} ms) must span at least {MIN_TIMEOUT_STEPS} steps: "
            f"use a time scale of at least {least:g}, or a longer {name}"
        )


def wall_period_ns(step_s: float, args, timeouts_ms: dict[str, float], mavlink: bool = False) -> int:
    """The wall-clock period of one step of ``step_s``: ``step_s / --time-scale`` (ns), after the
    process has checked the scale against its own timeouts (:func:`check_time_scale`)."""
    scale = getattr(args, "time_scale", 1.0)
    check_time_scale(scale, step_s, timeouts_ms, getattr(args, "mode", "realtime"), mavlink)
    return int(round(step_s / scale * 1e9))


def torque_age_ms(applied_step: np.ndarray, step_s: float) -> np.ndarray:
    """Per step, how old the applied torque was: this step minus the step it was computed for, in ms.

    NaN where no torque had arrived yet (``applied_step`` -1). In lockstep it is 0 on every step
    that got its own torque; in real time it is at least one step, and a stall anywhere in the loop
    (plant, controller, bridge, or the host) shows as a run of growing ages.
    """
    applied_step = np.asarray(applied_step, dtype=float)
    age = np.arange(len(applied_step)) - applied_step
    return np.where(applied_step >= 0, age * step_s * 1e3, np.nan)


def node_scenario(args):
    """The scenario of a process's arguments, with ``--duration``, and its step ``h`` (``--rate``)."""
    from hil.scenario import load_scenario  # noqa: PLC0415

    scenario = load_scenario(args.scenario)
    if args.duration:
        scenario = scenario.with_duration(args.duration)
    return scenario, (1.0 / args.rate if args.rate else scenario.scenario.step_s)
