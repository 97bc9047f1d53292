"""The common shell of a bench process: its report and row logs, its endpoint and scenario from
the command line (the options: :mod:`hil.realtime.options`), and :func:`run_node`, which turns a
crash into a readable log and an exit code.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path

import numpy as np

from hil.io.protocol import LinkStats
from hil.realtime.transport import Endpoint, parse_address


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
        self.file = open(self.path, "wb", buffering=1 << 16)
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
    import tempfile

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
        except Exception as exc:
            self.report["ok"] = False
            self.report["error"] = f"{type(exc).__name__}: {exc}"
            self.log.error("failed:\n%s", traceback.format_exc())
        finally:
            self.report["rss_mb_at_end"] = rss_mb()
            self.report["events"] = self.events
            if self.out:
                (self.out / f"{self.name}.json").write_text(json.dumps(self.report, indent=2, default=float))
        return code if self.report.get("ok") else (code or 1)


def run_node(name: str, prog: str, description: str, add_arguments, factory, argv=None) -> int:
    """Parse the arguments, build the process object inside the node's guard, run it."""
    import argparse

    parser = argparse.ArgumentParser(prog=prog, description=description)
    add_arguments(parser)
    args = parser.parse_args(argv)
    node = Node(name, args.out)
    return node.run_guarded(lambda: factory(args, node).main())


def node_endpoint(args, name: str, node: Node, **kw) -> Endpoint:
    """The process's bound endpoint from its shared arguments: bind, poll, key, recorder copies."""
    from hil.io.keys import read_key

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
    configure_receiver(endpoint, args)
    endpoint.on_peer = lambda kind, info: node.event(kind, info.pop("sim_time_s"), **info)
    return endpoint


def configure_receiver(endpoint: Endpoint, args) -> None:
    """Who may send the process CONTROL (``--control-from``), and how long refusing a peer may last
    before it is a lock-out (the process's peer timeout: ``--peer-timeout-ms``, the plant's
    ``--watchdog-ms``)."""
    senders = getattr(args, "control_from", None)
    if senders:
        endpoint.control_from = frozenset(parse_address(a) for a in senders)
    timeout_ms = getattr(args, "peer_timeout_ms", None) or getattr(args, "watchdog_ms", None)
    if timeout_ms:
        endpoint.lockout_ns = int(timeout_ms * 1e6)


def node_scenario(args):
    """The scenario of a process's arguments, with ``--duration``, and its step ``h`` (``--rate``)."""
    from hil.config.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    if args.duration:
        scenario = scenario.with_duration(args.duration)
    return scenario, (1.0 / args.rate if args.rate else scenario.scenario.step_s)
