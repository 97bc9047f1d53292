"""The common shell of a bench process: its report and row logs, its endpoint and scenario from
the command line (the options: :mod:`hil.realtime.options`), and :func:`run_node`, which turns a
crash into a readable log and an exit code (:mod:`hil.realtime.health`).

Nothing here touches the disk on a process's real-time path: per-step rows go to memory and a
writer thread (:class:`RowLog`); the report's space is reserved before the run starts
(:meth:`Node.write_report`); a write error becomes one ``log_write_failed`` event and the loop
goes on.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import queue
import resource
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hil.io.protocol import LinkStats
from hil.realtime import health
from hil.realtime.transport import SPIN_S, Endpoint, parse_address

BLOCK_ROWS = 1024
"""Rows per block of a :class:`RowLog`: the real-time path fills a block in memory; the writer
thread writes whole blocks (about 1 s of plant rows at 1 kHz, 250 kB)."""

ROW_MEMORY_LIMIT_MB = 64.0
"""How much a :class:`RowLog` keeps in memory when it cannot write (the disk is full, read-only
or failing) or while its writes lag: 64 MB are about 4.5 minutes of plant rows at 1 kHz. Past it
the newest rows are dropped and counted (``rows_dropped``), so the log stays a prefix of the run."""

REPORT_RESERVE_BYTES = 1 << 20
"""The space each process reserves for its report before the run starts (1 MB), so that a disk
that fills during the run cannot take the report."""

_NODE: Node | None = None  # this process's node (one per process): where row logs report errors


def _write_all(fd: int, data: memoryview) -> int:
    """Write ``data`` to ``fd``; the bytes written. ``OSError`` (with ``.written``) on a failure."""
    done = 0
    while done < len(data):
        try:
            n = os.write(fd, data[done:])
        except OSError as exc:
            exc.written = done  # type: ignore[attr-defined]
            raise
        if n == 0:
            error = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            error.written = done  # type: ignore[attr-defined]
            raise error
        done += n
    return done


class RowLog:
    """Per-step rows of float64, buffered in memory and written to a file by a thread.

    The real-time path (:meth:`append`) only copies a row into the current block of
    :data:`BLOCK_ROWS` rows and, when the block is full, hands it to the writer thread: no disk
    access, no lock held for long. Long runs keep memory flat (10 minutes at 1 kHz are 600,000
    rows, which would otherwise stay in memory in every process).

    A write error (``ENOSPC``, ``EROFS``, ``EIO``, ``EFBIG``...) calls ``on_error`` once (the
    node records a ``log_write_failed`` event) and the log goes on in memory: the rows that
    were not written are kept, up to :data:`ROW_MEMORY_LIMIT_MB` (also while writes lag behind);
    past it the newest rows are dropped and counted in ``rows_dropped``, so the rows returned are
    always a prefix of the run. ``names`` are ``(name, width)`` pairs; :meth:`read` returns one
    array per name.
    """

    def __init__(
        self,
        path: Path,
        names: list[tuple[str, int]],
        on_error: Callable[[str, float], None] | None = None,
        memory_limit_mb: float = ROW_MEMORY_LIMIT_MB,
    ) -> None:
        self.path = Path(path)
        self.names = names
        self.width = sum(w for _, w in names)
        edges = np.cumsum([0] + [w for _, w in names])
        # each name's columns: an index for a width of 1 (a scalar goes in as it is), else a slice
        self._columns = [
            int(a) if b - a == 1 else slice(int(a), int(b))
            for a, b in zip(edges[:-1], edges[1:], strict=True)
        ]
        self.on_error = on_error
        self.limit_rows = max(BLOCK_ROWS, int(memory_limit_mb * 1e6 / (8 * self.width)))
        self.rows = 0  # appended
        self.rows_on_disk = 0
        self.rows_dropped = 0
        self.error: str | None = None
        self.block = np.empty((BLOCK_ROWS, self.width))
        self.fill = 0
        self.kept: list[np.ndarray] = []  # rows not written (after an error), in order
        self.kept_rows = 0
        self.handed_rows = 0  # given to the writer (counted by the real-time side only)
        self.done_rows = 0  # of those, written or kept (counted by the writer only)
        self.dropping = False
        self.queue: queue.SimpleQueue[np.ndarray | None] = queue.SimpleQueue()
        self.fd: int | None = None
        try:
            self.fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        except OSError as exc:
            self._failed(exc, 0.0)
        self.thread = threading.Thread(target=self._writer, name=f"rowlog-{self.path.name}", daemon=True)
        self.thread.start()

    # --- the real-time side -------------------------------------------------------------------
    def append(self, *parts) -> None:
        """One row (its parts in the order of ``names``): a copy into memory, nothing else. Each
        part is written into its columns by index (a scalar, a vector, or an array of that many
        values); a part of the wrong size, or a part too many or too few, raises ``ValueError``."""
        if self.dropping:
            self.rows += 1
            self.rows_dropped += 1
            return
        row = self.block[self.fill]
        for columns, part in zip(self._columns, parts, strict=True):
            if getattr(part, "ndim", 0) > 1:  # a block (7, 3): its values in order
                part = part.reshape(-1)
            row[columns] = part
        self.fill += 1
        self.rows += 1
        if self.fill == BLOCK_ROWS:
            self._hand_off()

    def _hand_off(self) -> None:
        block, self.fill = self.block[: self.fill], 0
        self.block = np.empty((BLOCK_ROWS, self.width))
        pending = self.handed_rows - self.done_rows  # not written yet, or kept in memory
        if pending + self.kept_rows + len(block) > self.limit_rows:
            self.dropping = True  # sticky: the rows kept stay a prefix of the run
            self.rows_dropped += len(block)
            return
        self.handed_rows += len(block)
        self.queue.put(block)

    # --- the writer thread --------------------------------------------------------------------
    def _failed(self, exc: OSError, first_step: float) -> None:
        name = errno.errorcode.get(exc.errno or 0, "")
        self.error = f"{self.path}: {exc.strerror or exc}" + (f" ({name})" if name else "")
        if self.on_error is not None:
            self.on_error(self.error, first_step)

    def _writer(self) -> None:
        while True:
            block = self.queue.get()
            if block is None:
                return
            if self.error is None and self.fd is not None:
                try:
                    _write_all(self.fd, memoryview(block.astype("<f8").tobytes()))
                    self.rows_on_disk += len(block)
                    self.done_rows += len(block)
                    continue
                except OSError as exc:
                    written = getattr(exc, "written", 0) // (8 * self.width)
                    self.rows_on_disk += written
                    self.done_rows += written
                    block = block[written:]
                    self._failed(exc, float(block[0, 0]) if len(block) else 0.0)
            self.kept.append(block)
            self.kept_rows += len(block)
            self.done_rows += len(block)

    # --- the end of the run -------------------------------------------------------------------
    def read(self) -> dict[str, np.ndarray]:
        """Every row kept (on disk, then in memory), one array per name; the file is removed."""
        if self.fill and not self.dropping:
            self._hand_off()
        self.queue.put(None)
        self.thread.join()
        parts: list[np.ndarray] = []
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None
            try:  # a bounded read: the file may be a device (/dev/full reads zeros for ever)
                data = np.fromfile(self.path, dtype="<f8", count=self.rows_on_disk * self.width)
                parts.append(data.reshape(-1, self.width))
            except (OSError, ValueError) as exc:
                self.error = self.error or f"{self.path}: cannot read back: {exc}"
                self.rows_dropped += self.rows_on_disk + self.kept_rows
                self.kept, self.kept_rows = [], 0
            try:
                self.path.unlink(missing_ok=True)
            except OSError:
                pass
        data = np.concatenate(parts + self.kept) if parts or self.kept else np.zeros((0, self.width))
        out, col = {}, 0
        for name, width in self.names:
            block = data[:, col : col + width]
            out[name] = block[:, 0] if width == 1 else block
            col += width
        return out

    def status(self) -> dict[str, Any]:
        """What the log kept: for the process's report."""
        return {
            "rows": self.rows,
            "rows_on_disk": self.rows_on_disk,
            "rows_kept_in_memory": self.kept_rows,
            "rows_dropped": self.rows_dropped,
            "error": self.error,
        }


def row_log(out: Path | None, name: str, names: list[tuple[str, int]]) -> RowLog:
    """A :class:`RowLog` in the run directory, or in a temporary file when there is none. Its write
    errors go to this process's :class:`Node` (one ``log_write_failed`` event)."""
    import tempfile

    directory = out if out is not None else Path(tempfile.mkdtemp(prefix="hil-"))
    node = _NODE
    log = RowLog(
        directory / f".{name}.rows",
        names,
        on_error=(lambda error, step: node.write_failed(error, step=step)) if node is not None else None,
    )
    if node is not None:
        node.row_logs[name] = log
    return log


def rss_mb() -> float:
    """Resident memory of this process (MB), from /proc."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 1e6
    except (OSError, ValueError, IndexError):
        return float("nan")


def cpu_s() -> float:
    """CPU time (user and system) this process has used so far, in seconds."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def link_summary(receiver: LinkStats | None) -> dict:
    """A link's counters as its receiver saw them (the launcher adds the sender's ``sent``)."""
    return receiver.as_dict() if receiver is not None else LinkStats("none").as_dict()


class Terminated(Exception):
    """SIGTERM arrived: the process stops where it is, and its guard still writes the report."""


class UsageError(Exception):
    """A bad option or an unusable path, found before the process started its loop: one line
    (naming the option, the value and the reason), exit code 2, no traceback."""


def read_report(path: Path) -> dict[str, Any] | None:
    """A process's JSON report, or ``None`` when there is none (not written, or unreadable)."""
    try:
        text = path.read_text()
        report = json.loads(text)
    except (OSError, ValueError):
        return None
    return report if isinstance(report, dict) else None


class Node:
    """What every bench process shares: a run directory, a log file, a JSON report at exit.

    ``run_guarded(main)`` runs ``main`` and, whatever happens (an exception, SIGTERM), writes
    ``DIR/NAME.json`` with ``ok``, ``error``, ``exit_code`` and the node's report, and logs the
    traceback to ``DIR/NAME.log``. A process that dies therefore leaves a readable log. The
    report's space is reserved when the node is made (:data:`REPORT_RESERVE_BYTES`), so a disk
    that fills during the run still takes it.
    """

    def __init__(self, name: str, out_dir: str | Path | None) -> None:
        global _NODE
        self.name = name
        self.out = Path(out_dir) if out_dir else None
        self.log = logging.getLogger(f"hil.{name}")
        self.log.setLevel(logging.INFO)
        self.log.handlers.clear()
        stream = logging.StreamHandler(sys.stderr)
        stream.setFormatter(logging.Formatter(f"{name}: %(message)s"))
        self.log.addHandler(stream)
        self.reserve: Path | None = None
        if self.out:
            self.out.mkdir(parents=True, exist_ok=True)
            handler = logging.FileHandler(self.out / f"{name}.log", mode="w")
            handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
            self.log.addHandler(handler)
            self.reserve = reserve_file(self.out / f".{name}.json.reserve", REPORT_RESERVE_BYTES)
        self.report: dict = {"name": name, "pid": os.getpid()}
        self.events: list[dict] = []
        self.row_logs: dict[str, RowLog] = {}
        self.endpoints: list[Endpoint] = []  # node_endpoint's: their recorder copies are flushed at the end
        self.step_s = 0.0  # the process's step (set by node_scenario): a row's step to sim time
        self.write_errors: list[str] = []
        _NODE = self

    def event(self, kind: str, sim_time_s: float, **detail) -> None:
        record = {"kind": kind, "sim_time_s": sim_time_s, "wall_time_ns": time.time_ns(), **detail}
        self.events.append(record)
        self.log.warning("event %s at t=%.3f s %s", kind, sim_time_s, detail or "")

    def write_failed(self, error: str, step: float | None = None) -> None:
        """A log of this process could not be written: one ``log_write_failed`` event (the first),
        every error in the report (``write_errors``, bounded). The loop goes on."""
        if len(self.write_errors) < 20:
            self.write_errors.append(error)
        if len(self.write_errors) == 1:
            sim_time = float(step) * self.step_s if step is not None else 0.0
            self.event("log_write_failed", sim_time, error=error)

    def ready(self, address) -> None:
        """Tell a launcher this node is bound and built (one line on stdout)."""
        self.report["rss_mb_at_ready"] = rss_mb()
        print(f"READY {self.name} {address[0]}:{address[1]}", flush=True)

    def save_arrays(self, **arrays) -> None:
        """``DIR/NAME.npz``; a write error is recorded (:meth:`write_failed`), not raised."""
        if not self.out:
            return
        path = self.out / f"{self.name}.npz"
        try:
            np.savez(path, **arrays)
        except OSError as exc:
            self.write_failed(f"{path}: {exc.strerror or exc}")
            try:
                path.unlink(missing_ok=True)  # not a truncated archive that looks like one
            except OSError:
                pass

    def write_report(self) -> None:
        """``DIR/NAME.json``, into the space reserved for it, then renamed: a reader never sees
        half a report. Without a reservation (or if the report outgrew it), a plain write; if
        that fails too, the report goes to stderr."""
        if not self.out:
            return
        text = json.dumps(self.report, indent=2, default=float).encode()
        path = self.out / f"{self.name}.json"
        try:
            if self.reserve is not None and len(text) <= REPORT_RESERVE_BYTES:
                fill_reserved(self.reserve, text)
                os.replace(self.reserve, path)
            else:
                path.write_bytes(text)
            self.reserve = None
        except OSError as exc:
            print(f"{self.name}: cannot write {path}: {exc.strerror or exc}", file=sys.stderr)
        finally:
            if self.reserve is not None:
                self.reserve.unlink(missing_ok=True)

    def run_guarded(self, main: Callable[[], int]) -> int:
        """Run ``main``; the exit code is its own, or :data:`health.EXIT_LOOP_FAILED` when the
        process recorded an event that makes a run failed (:data:`health.FAILED`), or
        :data:`health.EXIT_CRASH` on an exception. SIGTERM stops ``main`` with :class:`Terminated`
        (unless the process handles SIGTERM itself), and the report is written all the same."""

        def on_term(signum, frame):
            raise Terminated("terminated by SIGTERM")

        if threading.current_thread() is threading.main_thread():
            if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
                signal.signal(signal.SIGTERM, on_term)
        code = health.EXIT_CRASH
        try:
            code = main()
        except KeyboardInterrupt:
            self.report["error"] = "interrupted"
            code = health.EXIT_CRASH
        except Terminated as exc:
            self.report["error"] = str(exc)
            code = health.EXIT_CRASH
        except UsageError as exc:
            self.report["error"] = str(exc)
            self.log.error("%s", exc)
            code = health.EXIT_USAGE
        except Exception as exc:
            self.report["error"] = f"{type(exc).__name__}: {exc}"
            self.log.error("failed:\n%s", traceback.format_exc())
            code = health.EXIT_CRASH
        finally:
            for endpoint in self.endpoints:  # the copies still batched for the recorder, even after a crash
                endpoint.flush()
            failed = [e["kind"] for e in self.events if health.classify(e["kind"]) == health.FAILED_VERDICT]
            if code == health.EXIT_OK and failed:
                code = health.EXIT_LOOP_FAILED
                self.report["error"] = f"the loop failed: {', '.join(sorted(set(failed)))}"
            self.report["ok"] = code == health.EXIT_OK
            self.report["exit_code"] = code
            self.report["rss_mb_at_end"] = rss_mb()
            self.report["cpu_s"] = cpu_s()
            self.report["events"] = self.events
            if self.row_logs:
                self.report["row_logs"] = {name: log.status() for name, log in self.row_logs.items()}
            if self.write_errors:
                self.report["write_errors"] = self.write_errors
            self.write_report()
        return code


def reserve_file(path: Path, size: int) -> Path | None:
    """Allocate ``size`` bytes at ``path`` now (``posix_fallocate``), for a file written later;
    ``None`` when the file system cannot (then the later write is a plain one)."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    except OSError:
        return None
    try:
        os.posix_fallocate(fd, 0, size)
        return path
    except OSError:
        os.close(fd)
        fd = -1
        path.unlink(missing_ok=True)
        return None
    finally:
        if fd >= 0:
            os.close(fd)


def fill_reserved(path: Path, data: bytes) -> None:
    """Write ``data`` at the start of a reserved file and cut it to that length (no allocation)."""
    fd = os.open(path, os.O_WRONLY)
    try:
        view, done = memoryview(data), 0
        while done < len(data):
            done += os.pwrite(fd, view[done:], done)
        os.ftruncate(fd, len(data))
    finally:
        os.close(fd)


def run_node(name: str, prog: str, description: str, add_arguments, factory, argv=None) -> int:
    """Parse the arguments, build the process object inside the node's guard, run it."""
    from hil.realtime.options import Parser  # one-line usage errors, exit 2; defaults shown

    parser = Parser(prog=prog, description=description)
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
        spin_s=SPIN_S if getattr(args, "poll", "block") == "spin" else 0.0,
        key=read_key(args.key_file) if args.key_file else None,
        **kw,
    )
    if getattr(args, "recorder", None):
        endpoint.copy_to = parse_address(args.recorder)
    configure_receiver(endpoint, args)
    endpoint.on_peer = lambda kind, info: node.event(kind, info.pop("sim_time_s"), **info)
    node.endpoints.append(endpoint)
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
    """The scenario of a process's arguments, with ``--duration`` and ``--actuation``, and its step
    ``h`` (``--rate``)."""
    from hil.config.loading import OptionError
    from hil.config.scenario import load_scenario
    from hil.realtime.options import actuation_scenario

    scenario = load_scenario(args.scenario)
    if args.duration:
        scenario = scenario.with_duration(args.duration)
    try:
        scenario = actuation_scenario(scenario, getattr(args, "actuation", None))
    except OptionError as exc:
        raise UsageError(str(exc)) from None
    h = 1.0 / args.rate if args.rate else scenario.scenario.step_s
    if _NODE is not None:
        _NODE.step_s = h
    return scenario, h
