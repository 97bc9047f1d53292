"""`hil run`: launch plant server, controller client and servo bridge on loopback, run, summarise.

The launcher picks free loopback ports, starts the three processes (each its own Python
process, exactly as ``hil plant`` / ``hil controller`` / ``hil bridge`` would run on three
hosts), waits until each says ``READY``, sends ``START`` to the plant, and waits for the run to
end.

If a process dies, the launcher names the one that died first, from the exit statuses and the
order it saw them in (it polls every few milliseconds and stamps each exit), gives the others a
grace to notice by their own peer timeouts, tells them to stop (CONTROL STOP, then SIGTERM, which
each process turns into a report), and only kills what is still running after that. The summary
is always written, with every report that exists (:func:`hil.bench.summary.summarise`), and
``hil run`` exits with the code of :mod:`hil.realtime.health`.
"""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from hil.bench.options import LINKS, MODULES, PROCESSES, BenchError, BenchOptions, _default_out, free_ports
from hil.bench.summary import recording_missing, set_verdict, summarise
from hil.config.loading import OptionError
from hil.config.scenario import load_scenario
from hil.io.protocol import ControlCode, MessageType, encode
from hil.realtime import health
from hil.realtime.cpu_latency import CpuLatency
from hil.realtime.node import fill_reserved, read_report, reserve_file
from hil.realtime.options import PROCESS_OPTIONS, actuation_scenario

POLL_S = 0.005
"""How often the launcher polls its children's exit statuses while the run goes on."""
GRACE_S = 1.0
"""After a process died: how long the others get to notice it by their own peer timeouts (100 ms
by default) and record it, before the launcher tells them to stop."""
STOP_WAIT_S = 5.0
"""How long a process told to stop (CONTROL STOP) gets to finish and write its report."""
TERM_WAIT_S = 3.0
"""How long a process sent SIGTERM gets to write its report before it is killed."""
SUMMARY_RESERVE_BYTES = 4 << 20
"""Space reserved for summary.json before the run starts, so that a disk filled by the run still
takes the summary."""


class RunRefused(BenchError):
    """The run was refused before anything started (a bad option, an unwritable run directory or
    MCAP location): ``hil run`` exits 2 with this one line."""


class RunFailed(BenchError):
    """The run happened, and a process died or crashed in it (``exit_code`` 4, EXIT_PEER_DIED).
    ``summary`` is the run's summary, written to the run directory, verdict ``failed``."""

    def __init__(self, message: str, summary: dict, exit_code: int) -> None:
        super().__init__(message)
        self.summary = summary
        self.exit_code = exit_code


def _at(ports: dict[str, int], name: str) -> str:
    return f"127.0.0.1:{ports[name]}"


def _destination(link: str, ports: dict[str, int]) -> str:
    """Where the sender of ``link`` sends: the receiver, or the link's netem proxy."""
    return _at(ports, f"netem-{link}" if f"netem-{link}" in ports else LINKS[link][1])


def _command(name: str, options: BenchOptions, ports: dict[str, int], out: Path) -> list[str]:
    """The command line of process ``name``: each ``hil run`` option it has (its value, unless it is
    the default), the launcher's wiring of it (addresses, run directory, waits), its extra arguments."""
    forwarded = [
        word for opt in PROCESS_OPTIONS[name] if opt.run for word in opt.argv(getattr(options, opt.dest))
    ]
    wiring = _WIRING[name](options, ports, out)
    return [sys.executable, "-m", MODULES[name], *forwarded, *wiring, *options.extra.get(name, [])]


def _node(name: str, options: BenchOptions, ports: dict[str, int], out: Path) -> list[str]:
    """The wiring the plant, the controller and the bridge share: run directory, wait, address, recorder."""
    # real time: the controller polls (with sched_yield) for the state from the other CPU, so it
    # is hot when it comes; the bridge sleeps in select, and the command wakes it on its own CPU at
    # the controller's yield: the schedule measured best (bench/bench_realtime.py, docs/bench.md)
    lockstep = LOCKSTEP_POLL if options.lockstep_schedule == "shared" else "busy"
    poll = options.poll or (
        lockstep
        if options.mode == "lockstep"
        else (REALTIME_CONTROLLER_POLL if name == "controller" else "block")
    )
    words = ["--out", str(out), "--poll", poll, "--bind", _at(ports, name)]
    # CONTROL (stop, pause...): the plant's from the launcher; its peers' from the plant (which passes
    # on what it is told) and from the launcher (which stops them itself when the plant died)
    senders = ["launcher"] if name == "plant" else ["plant", "launcher"]
    words += ["--control-from", *(_at(ports, sender) for sender in senders)]
    return words + (["--recorder", _at(ports, "recorder")] if options.record else [])


def _plant(options: BenchOptions, ports: dict[str, int], out: Path) -> list[str]:
    notify = ["--notify", _at(ports, "controller"), _at(ports, "bridge")]
    return [*_node("plant", options, ports, out), "--controller", _destination("state", ports), *notify]


def _controller(options: BenchOptions, ports: dict[str, int], out: Path) -> list[str]:
    return [*_node("controller", options, ports, out), "--bridge", _destination("command", ports)]


def _bridge(options: BenchOptions, ports: dict[str, int], out: Path) -> list[str]:
    words = [*_node("bridge", options, ports, out), "--plant", _destination("delivered", ports)]
    if options.backend == "mavlink":
        stand_in = _stand_in(options)
        if stand_in:  # else --device (forwarded) is the vehicle's link
            words += ["--device", f"udpout:{_at(ports, 'vehicle')}"]
        if options.mode == "lockstep":
            words += ["--lockstep"] + (["--sim-clock"] if stand_in else [])
    steps = options.netem_specs().get("command")
    if steps is not None and steps.steps is not None:
        words += ["--delay-steps", str(steps.steps)]
    return words


def _recorder(options: BenchOptions, ports: dict[str, int], out: Path) -> list[str]:
    mcap = options.mcap or str(run_mcap(out))
    words = ["--out", str(out), "--bind", _at(ports, "recorder"), "--mcap", mcap, "--run-dir", str(out)]
    plan = cpu_plan(options.pin, options.mode, options.lockstep_schedule)
    if options.mode == "lockstep" and plan and plan["recorder"].isdisjoint(plan["plant"] | plan["bridge"]):
        # lockstep, on CPUs of its own (cpu_plan): a lower priority would only lose it to other work
        words += ["--nice", "0"]
    return [*words, "--control-from", _at(ports, "launcher")]


def run_mcap(out: Path) -> Path:
    """The MCAP of a run: inside its run directory, named after it (``RUN/RUN.mcap``), as a ROS 2
    bag keeps its MCAP inside the bag's directory."""
    return out / f"{out.name}.mcap"


def _stand_in(options: BenchOptions) -> bool:
    """Whether ``hil run`` starts the stand-in vehicle: the mavlink backend with no ``--device``."""
    return options.backend == "mavlink" and options.fake_vehicle and not options.device


def _vehicle(options: BenchOptions, ports: dict[str, int], out: Path) -> list[str]:
    """The stand-in: stock ArduPlane parameters plus the vehicle file's (``hil vehicle params``)."""
    clock = ["--clock", "sim"] if options.mode == "lockstep" else []
    device = f"udpin:{_at(ports, 'vehicle')}"
    words = ["--device", device, "--vehicle", str(options.vehicle), "--vehicle-params"]
    return [*words, "--report", str(out / "vehicle.json"), *clock, *options.vehicle_args]


_WIRING = {
    "plant": _plant,
    "controller": _controller,
    "bridge": _bridge,
    "recorder": _recorder,
    "vehicle": _vehicle,
}
"""What the launcher itself gives each process: where it listens and sends, its run directory, its wait."""


LOCKSTEP_PLANS = ("shared", "split")
"""How lockstep places its processes (measured by bench/bench_loop.py, docs/bench.md): ``shared``
puts the plant, the controller and the bridge on one CPU (each hop a hand-off on that CPU) and the
recorder on the others; ``split`` is the real-time plan."""
LOCKSTEP_PLAN = "shared"
LOCKSTEP_POLL = "block"
REALTIME_CONTROLLER_POLL = "busy"
"""How the controller waits for a state in real time by default: polling keeps its CPU hot (loop
latency p50 231 us against 411 us for ``expect``, on an idle host; bench/bench_realtime.py)."""
"""How the lockstep processes wait for a datagram by default (``--poll``; bench/bench_loop.py)."""


def cpu_plan(pin: bool, mode: str = "realtime", plan: str | None = None) -> dict[str, set[int]]:
    """Which CPUs each process may run on.

    Real time (and lockstep's ``split`` plan): the plant alone on the first CPU, the rest on the
    others; the plant's timer spins, and anything sharing its CPU shows up as step lateness.
    Lockstep (``shared``, the default, :data:`LOCKSTEP_PLAN`): the plant, the controller and the
    bridge on the first CPU, where only one of them has work at a time and each hop is a hand-off
    without the wake-up of another CPU; the recorder on the others. A stand-in vehicle and the netem
    proxies, links of the same chain, go where the bridge goes.
    """
    cpus = sorted(os.sched_getaffinity(0))
    if not pin or len(cpus) < 2:
        return {}
    first, rest = {cpus[0]}, set(cpus[1:])
    if mode == "lockstep" and (plan or LOCKSTEP_PLAN) == "shared":
        return {"plant": first, "controller": first, "bridge": first, "recorder": rest}
    return {"plant": first, "controller": rest, "bridge": rest, "recorder": rest}


def _read_report(out: Path, name: str) -> dict:
    path = out / f"{name}.json"
    report = read_report(path)
    if report is None:
        if path.exists():
            return {"ok": False, "error": f"report {path} unreadable"}
        return {"ok": False, "error": "no report written (killed, or the disk was full?)"}
    return report


def _probe_write(probe: Path) -> None:
    """Write a few bytes to ``probe`` and remove it, whether or not the write worked (a full disk
    creates the file and then fails the write: nothing is left behind). ``OSError`` if it failed."""
    try:
        probe.write_bytes(b"ok")
    finally:
        probe.unlink(missing_ok=True)


def _check_writable(path: Path, option: str) -> None:
    """:class:`BenchError` (one line: the option, the path, the reason) when ``path`` cannot be
    written: its directory is missing and cannot be made, is read-only, or is not a directory."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.exists():
            with open(path, "ab"):
                pass
        else:
            _probe_write(path.with_name(f".{path.name}.write-test"))
    except OSError as exc:
        raise BenchError(f"{option} {path}: cannot write there: {exc.strerror or exc}") from None


def _write_json(path: Path, data: dict, reserved: Path | None = None) -> str | None:
    """Write ``data`` to ``path`` whole or not at all (into ``reserved`` space if given, or a
    temporary file, then renamed). The error in words, or ``None``."""
    text = json.dumps(data, indent=2, default=float).encode()
    try:
        if reserved is not None and reserved.exists() and len(text) <= SUMMARY_RESERVE_BYTES:
            fill_reserved(reserved, text)
            os.replace(reserved, path)
        else:
            temporary = path.with_name(f".{path.name}.tmp")
            try:
                temporary.write_bytes(text)
                os.replace(temporary, path)
            finally:
                temporary.unlink(missing_ok=True)
        return None
    except OSError as exc:
        return f"cannot write {path}: {exc.strerror or exc}"


def _no_log_reason(out: Path) -> str:
    """Why a process that died at start left an empty log: most often, a full disk."""
    try:
        stat = os.statvfs(out)
    except OSError as exc:
        return f"(its log is empty; the run directory {out} cannot be read: {exc.strerror or exc})"
    free = stat.f_bavail * stat.f_frsize
    if free < 1 << 20:
        return f"(its log is empty: the disk of the run directory {out} is full, {free:,} bytes free)"
    return "(its log is empty)"


def _log_tail(out: Path, name: str, lines: int = 8) -> str:
    for suffix in (".log", ".stderr"):
        path = out / f"{name}{suffix}"
        if path.exists() and path.stat().st_size:
            return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    return ""


class Bench:
    """The three processes of one run. ``run_bench`` is ``start()``, ``wait()``, ``collect()``.

    Tests use the steps separately, e.g. to kill a process or to fire bad datagrams mid-run.
    """

    def __init__(self, options: BenchOptions) -> None:
        self.options = options
        self._mcap = options.mcap
        scenario = load_scenario(options.scenario)  # config errors surface before anything starts
        if options.duration:
            scenario = scenario.with_duration(options.duration)
        try:  # the plant and the controller apply --actuation to their scenario the same way
            scenario = actuation_scenario(scenario, options.actuation)
        except OptionError as exc:
            raise BenchError(str(exc)) from None
        self.scenario = scenario
        self.out = Path(options.out) if options.out else _default_out(scenario.scenario.name)
        try:  # a clear error before anything starts, not a traceback from a child
            self.out.mkdir(parents=True, exist_ok=True)
            _probe_write(self.out / ".write-test")
        except OSError as exc:
            raise BenchError(f"cannot write the run directory {self.out}: {exc.strerror or exc}") from None
        if options.record:
            _check_writable(Path(options.mcap) if options.mcap else run_mcap(self.out), "--mcap")
        self.summary_reserve = reserve_file(self.out / ".summary.json.reserve", SUMMARY_RESERVE_BYTES)
        self.specs = options.netem_specs()
        step_s = 1.0 / options.rate if options.rate else scenario.scenario.step_s
        options.check_time_scale(step_s)
        if options.backend == "mavlink":
            from hil.config.vehicle import load_vehicle

            load_vehicle(options.vehicle)  # a bad vehicle file is a clear error before anything starts
            if not options.fake_vehicle and not options.device:
                raise BenchError("--no-fake-vehicle needs --device URL: the vehicle's MAVLink link")
        self.proxied = [link for link, spec in self.specs.items() if spec.steps is None]
        names = (*PROCESSES, "recorder", "vehicle", *(f"netem-{link}" for link in self.proxied))
        self.ports = dict(zip(names, free_ports(len(names)), strict=True))
        self.procs: dict[str, subprocess.Popen] = {}
        self.failure: str | None = None
        self.died = False  # a process died (hil run: exit code 4)
        self.first_dead: str | None = None
        self.launcher_events: list[dict] = []  # what the launcher itself saw (a process dying)
        self.exits: dict[str, tuple[int, float]] = {}  # name -> (exit code, when it was seen)
        self.stopped_by_launcher: set[str] = set()  # sent SIGTERM or SIGKILL by the launcher
        # every CONTROL datagram of the launcher leaves from this one address, which the plant and
        # the recorder are told to trust (--control-from); a datagram from any other is rejected
        self.launcher = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.launcher.bind(("127.0.0.1", 0))
        self.ports["launcher"] = self.launcher.getsockname()[1]
        self.started = time.monotonic()
        self.cpu_latency = CpuLatency(options.cpu_latency)
        self.key = None
        if options.key_file:
            from hil.io.keys import read_key

            self.key = read_key(options.key_file)

    def address(self, name: str) -> tuple[str, int]:
        return ("127.0.0.1", self.ports[name])

    def start(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        # the CPUs kept out of their idle halt from before the first process until the last has
        # stopped (collect, kill): no hop waits for a halted vCPU (hil.realtime.cpu_latency)
        self.cpu_latency.hold()
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        names = (
            ("recorder", "bridge", "controller", "plant")
            if self.options.record
            else ("bridge", "controller", "plant")
        )
        plan = cpu_plan(self.options.pin, self.options.mode, self.options.lockstep_schedule)
        if _stand_in(self.options):
            command = _command("vehicle", self.options, self.ports, self.out)
            self._spawn("vehicle", command, plan.get("bridge"), env)
        for i, link in enumerate(self.proxied):
            name = f"netem-{link}"
            sender, receiver = LINKS[link]
            command = [
                sys.executable,
                "-m",
                "netem_proxy.proxy",
                "--listen",
                f"127.0.0.1:{self.ports[name]}",
                "--forward",
                f"127.0.0.1:{self.ports[receiver]}",
                "--accept-from",  # the link's sender only: no flood relayed, no replies hijacked
                f"127.0.0.1:{self.ports[sender]}",
                "--seed",
                str(self.options.netem_seed + 10 * i),
                "--report",
                str(self.out / f"{name}.json"),
                *self.specs[link].text.split(),
            ]
            self._spawn(name, command, plan.get("bridge"), env)
        for name in names:
            self._spawn(name, _command(name, self.options, self.ports, self.out), plan.get(name), env)
        try:
            _wait_ready(self.procs, self.out, self.options.ready_timeout_s)
        except BenchError:
            self.kill()
            raise

    def _spawn(self, name: str, command: list[str], cpus: set[int] | None, env: dict) -> None:
        """Start one child: stdout for its READY line, stderr to NAME.stderr, its own session (Ctrl-C
        reaches the launcher only, which stops the children in order), pinned to ``cpus``."""
        self.procs[name] = subprocess.Popen(
            command,
            stdout=subprocess.PIPE,
            stderr=open(self.out / f"{name}.stderr", "w"),
            env=env,
            text=True,
            start_new_session=True,
            preexec_fn=(lambda c=cpus: os.sched_setaffinity(0, c)) if cpus else None,
        )

    def control(self, code: ControlCode, seq: int = 0, to: str = "plant") -> None:
        self.launcher.sendto(
            encode(MessageType.CONTROL, seq, 0, 0, code=code, key=self.key), self.address(to)
        )

    @property
    def mcap_path(self) -> Path:
        return Path(self._mcap) if self._mcap else run_mcap(self.out)

    def wait(self) -> None:
        self.failure = _supervise(self.procs, self, self.scenario.scenario.duration_s, self.options)

    def stop_recorder(self, timeout_s: float = 30.0) -> dict | None:
        proc = self.procs.get("recorder")
        if proc is None:
            return None
        if proc.poll() is None:
            self.launcher.sendto(
                encode(MessageType.CONTROL, 9, 0, 0, code=ControlCode.STOP, key=self.key),
                self.address("recorder"),
            )
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.terminate()
                proc.wait(5)
        report = _read_report(self.out, "recorder")
        report["exit_code"] = proc.returncode
        return report

    def kill(self) -> None:
        """Stop every child still running: SIGTERM (each writes its report), then SIGKILL."""
        alive = [proc for proc in self.procs.values() if proc.poll() is None]
        for proc in alive:
            proc.terminate()
        deadline = time.monotonic() + TERM_WAIT_S
        for proc in alive:
            try:
                proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        self.cpu_latency.release()

    def stop_proxies(self) -> dict:
        reports = {}
        for link in self.proxied:
            proc = self.procs.get(f"netem-{link}")
            if proc is not None and proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()
            path = self.out / f"netem-{link}.json"
            reports[link] = json.loads(path.read_text()) if path.exists() else {"error": "no report"}
        return reports

    def collect(self) -> dict:
        """Stop what still runs, read every report there is, write and return the summary."""
        netem = self.stop_proxies()
        vehicle = self.procs.get("vehicle")
        if vehicle is not None and vehicle.poll() is None:
            vehicle.terminate()
            try:
                vehicle.wait(10)
            except subprocess.TimeoutExpired:
                vehicle.kill()
        _stop(self, [name for name in PROCESSES if name in self.procs])
        self.cpu_latency.release()  # the loop has stopped; the recorder's drain needs no wake-ups
        reports = {name: _read_report(self.out, name) for name in PROCESSES}
        for name in PROCESSES:
            reports[name]["exit_code"] = self.procs[name].returncode if name in self.procs else None
        summary = summarise(self.scenario, self.options, reports, self.out, self.launcher_events)
        summary["wall_time_s"] = time.monotonic() - self.started
        summary["cpu_latency"] = self.cpu_latency.status
        vehicle_report = read_report(self.out / "vehicle.json")
        if vehicle_report is not None:
            summary["vehicle"] = vehicle_report
        if "mavlink" in reports["bridge"]:  # rates, feedback source, echo delay, link losses
            summary["mavlink"] = reports["bridge"]["mavlink"]
        if self.specs:
            summary["netem"] = {
                link: {
                    "spec": spec.text,
                    **({"report": netem[link]} if link in netem else {"steps": spec.steps}),
                }
                for link, spec in self.specs.items()
            }
        self._save(summary, self.summary_reserve)  # the recorder reads its link counters
        recorder = self.stop_recorder()
        if recorder is not None:
            summary["recording"] = {
                "mcap": recorder.get("mcap"),
                "rerun": recorder.get("rerun"),
                "messages": recorder.get("messages"),
                "lost": recorder.get("lost"),
                "rejected": recorder.get("rejected"),
                "write_error": recorder.get("write_error"),
                "exit_code": recorder.get("exit_code"),
                "error": recorder.get("error"),
                "missing": recording_missing(summary.get("links") or {}, recorder.get("messages") or {}),
            }
            set_verdict(summary)
            self._save(summary)
        self.kill()
        self.launcher.close()
        for leftover in self.out.glob(".*.json.reserve"):  # of a process that never wrote its report
            leftover.unlink(missing_ok=True)
        return summary

    def _save(self, summary: dict, reserved: Path | None = None) -> None:
        """summary.json, whole or not at all; a write error goes into the summary and its verdict."""
        error = _write_json(self.out / "summary.json", summary, reserved)
        if error is not None:
            summary.setdefault("write_errors", []).append(error)
            set_verdict(summary)


def run_bench(options: BenchOptions, log=print) -> dict:
    """Run the processes; return the summary, whatever its verdict (``hil run`` exits with
    :func:`hil.realtime.health.exit_code` of it). :class:`RunFailed` (with the summary and exit
    code 4) when a process died or crashed; :class:`RunRefused` when the run was refused before
    anything started; :class:`BenchError` when a process could not start.

    SIGINT or SIGTERM during the run stops it the normal way: the plant is told to stop, the
    peers and the recorder finish, the MCAP file is closed properly. ``summary["interrupted"]``
    names the signal.
    """
    try:
        bench = Bench(options)
    except BenchError as exc:
        raise RunRefused(str(exc)) from None
    interrupted: list[str] = []

    def on_signal(signum, frame):
        interrupted.append(signal.Signals(signum).name)
        bench.control(ControlCode.STOP, seq=2)

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        bench.start()
        bench.control(ControlCode.START)
        s = bench.scenario.scenario
        log(f"hil run: {s.name}, {options.mode}, {s.duration_s:g} s -> {bench.out}/")
        bench.wait()
    except BaseException:
        bench.kill()
        raise
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    summary = bench.collect()
    if interrupted:
        summary["interrupted"] = interrupted[0]
        bench._save(summary)
    crashed = [
        n
        for n in PROCESSES
        if summary["processes"][n]["exit_code"] not in (None, health.EXIT_OK, health.EXIT_LOOP_FAILED)
    ]
    if bench.died or crashed:
        name = bench.first_dead or crashed[0]
        p = summary["processes"].get(name, {})
        message = bench.failure or f"{name} ended with {health.describe_exit(p.get('exit_code'))}"
        if p.get("error"):
            message += f": {p['error']}"
        tail = _log_tail(bench.out, name)
        raise RunFailed(message + ("\n" + tail if tail else ""), summary, health.EXIT_PEER_DIED)
    return summary


def _wait_ready(procs: dict[str, subprocess.Popen], out: Path, timeout_s: float) -> None:
    pending = dict(procs)
    deadline = time.monotonic() + timeout_s
    while pending:
        for name, proc in list(pending.items()):
            if proc.poll() is not None:
                report = read_report(out / f"{name}.json") or {}
                if proc.returncode == health.EXIT_USAGE and report.get("error"):  # it refused, in one line
                    raise RunRefused(f"{name}: {report['error']}")
                tail = _log_tail(out, name) or _no_log_reason(out)
                raise BenchError(f"{name} exited before it was ready (code {proc.returncode}):\n{tail}")
        streams = {proc.stdout: name for name, proc in pending.items() if proc.stdout is not None}
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise BenchError(f"not ready after {timeout_s:.0f} s: {', '.join(pending)}")
        readable, _, _ = select.select(list(streams), [], [], min(remaining, 0.5))
        for stream in readable:
            line = stream.readline()
            if line.startswith("READY"):
                pending.pop(streams[stream])


def _loop_part(name: str) -> bool:
    """The processes the closed loop runs through (the recorder only watches it)."""
    return name in PROCESSES or name == "vehicle" or name.startswith("netem-")


def _seen_exits(procs: dict[str, subprocess.Popen], exits: dict[str, tuple[int, float]]) -> list[str]:
    """Poll every child; stamp each exit not seen before with the time it was seen."""
    now = time.monotonic()
    new = []
    for name, proc in procs.items():
        if name not in exits and proc.poll() is not None:
            exits[name] = (proc.returncode, now)
            new.append(name)
    return new


def _normal(code: int) -> bool:
    """An exit that a process chose: 0, or 3 (it recorded that the loop failed)."""
    return code in (health.EXIT_OK, health.EXIT_LOOP_FAILED)


def _first_dead(exits: dict[str, tuple[int, float]]) -> str | None:
    """The loop process seen dying first (a signal or an exit code other than 0 and 3); within
    one poll, the first in the order of the loop (plant, controller, bridge, the rest)."""
    order = {name: i for i, name in enumerate(PROCESSES)}
    dead = [(t, order.get(name, len(order)), name) for name, (code, t) in exits.items() if not _normal(code)]
    dead = [item for item in dead if _loop_part(item[2])]
    return min(dead)[2] if dead else None


def _died(bench: Bench, name: str, code: int, first: bool) -> None:
    bench.launcher_events.append(
        {
            "kind": "process_died",
            "process": name,
            "exit_code": code,
            "exit": health.describe_exit(code),
            "first": first,
            # when the launcher saw it end, from its start (it polls every POLL_S)
            "seen_at_s": round(bench.exits[name][1] - bench.started, 4) if name in bench.exits else None,
            "wall_time_ns": time.time_ns(),
            "sim_time_s": None,
        }
    )


def _watch(bench: Bench, seconds: float, names: list[str] | None = None) -> None:
    """Keep stamping exits for ``seconds``, or until every one of ``names`` has ended."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        _seen_exits(bench.procs, bench.exits)
        if names is not None and all(n in bench.exits for n in names):
            return
        time.sleep(POLL_S)


def _stop(bench: Bench, names: list[str]) -> list[str]:
    """Stop the processes ``names`` that still run: CONTROL STOP (they finish and write their
    reports), then SIGTERM (they write their reports), then SIGKILL. The ones it had to kill."""
    alive = [n for n in names if bench.procs[n].poll() is None]
    if not alive:
        _seen_exits(bench.procs, bench.exits)
        return []
    for name in alive:
        bench.control(ControlCode.STOP, seq=3, to=name)
    _watch(bench, STOP_WAIT_S, alive)
    alive = [n for n in alive if bench.procs[n].poll() is None]
    for name in alive:
        bench.stopped_by_launcher.add(name)
        bench.procs[name].terminate()
    _watch(bench, TERM_WAIT_S, alive)
    killed = [n for n in alive if bench.procs[n].poll() is None]
    for name in killed:
        bench.procs[name].kill()
        bench.procs[name].wait(5)
    _seen_exits(bench.procs, bench.exits)
    return killed


def _supervise(procs, bench: Bench, duration_s: float, options: BenchOptions) -> str | None:
    """Wait for the run to end; the failure in words, or None.

    The plant ending is the end of the run: the controller and the bridge got its STOP and
    follow (they may end a little before it, while it saves its arrays). A loop process that
    ends with a signal or an exit code other than 0 and 3 died: the first one is named, the others get
    :data:`GRACE_S` to notice it by their own peer timeouts, then are told to stop
    (:func:`_stop`), so that their reports are written. A dead recorder is recorded; the run goes
    on without a log."""
    limit = time.monotonic() + duration_s * (50.0 if options.mode == "lockstep" else 3.0) + 60.0
    failure = None
    while True:
        new = _seen_exits(procs, bench.exits)
        if "recorder" in new:
            bench.launcher_events.append(
                {
                    "kind": "recorder_died",
                    "process": "launcher",
                    "exit_code": bench.exits["recorder"][0],
                    "wall_time_ns": time.time_ns(),
                    "sim_time_s": None,
                }
            )
        if "plant" in new or any(_loop_part(n) and not _normal(bench.exits[n][0]) for n in new):
            break  # the end of the run, or a death (a peer's normal exit follows the plant's STOP)
        if time.monotonic() > limit:
            failure = "the plant did not finish in time"
            break
        time.sleep(POLL_S)
    first = _first_dead(bench.exits)
    if first is not None:
        code = bench.exits[first][0]
        bench.died, bench.first_dead = True, first
        failure = f"{first} died first ({health.describe_exit(code)})"
        _died(bench, first, code, first=True)
        _watch(bench, GRACE_S)  # the others notice by their own timeouts, and record it
    elif "plant" in bench.exits:
        _watch(bench, 2.0, [n for n in PROCESSES if n in procs])  # they follow the plant's STOP
    running = [n for n in PROCESSES if n in procs and procs[n].poll() is None]
    killed = _stop(bench, ["plant", *[n for n in running if n != "plant"]] if "plant" in running else running)
    for name, (code, _) in sorted(bench.exits.items(), key=lambda item: item[1][1]):
        if name == first or not _loop_part(name) or name in bench.stopped_by_launcher:
            continue
        if not _normal(code):
            _died(bench, name, code, first=False)
    for name in killed:
        failure = failure or f"{name} did not stop when told to (STOP, then SIGTERM)"
    return failure
