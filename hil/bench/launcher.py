"""`hil run`: launch plant server, controller client and servo bridge on loopback, run, summarise.

The launcher picks free loopback ports, starts the three processes (each its own Python
process, exactly as ``hil plant`` / ``hil controller`` / ``hil bridge`` would run on three
hosts), waits until each says ``READY``, sends ``START`` to the plant, and waits for the run to
end. If a process dies, the launcher stops the others and names the one that died and why.

The summary of a run is :func:`hil.bench.summary.summarise`.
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
from hil.bench.summary import summarise
from hil.config.scenario import load_scenario
from hil.io.protocol import ControlCode, MessageType, encode
from hil.realtime.options import PROCESS_OPTIONS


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
    poll = options.poll or (
        "busy" if options.mode == "lockstep" else ("block" if name == "plant" else "expect")
    )
    words = ["--out", str(out), "--poll", poll, "--bind", _at(ports, name)]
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
    mcap = options.mcap or str(out.with_suffix(".mcap"))
    return ["--out", str(out), "--bind", _at(ports, "recorder"), "--mcap", mcap, "--run-dir", str(out)]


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


def cpu_plan(pin: bool) -> dict[str, set[int]]:
    """Which CPUs each process may run on: the plant alone on the first, the rest on the others.

    The plant's timer spins; anything sharing its CPU shows up directly as step lateness.
    """
    cpus = sorted(os.sched_getaffinity(0))
    if not pin or len(cpus) < 2:
        return {}
    rest = set(cpus[1:])
    return {"plant": {cpus[0]}, "controller": rest, "bridge": rest, "recorder": rest}


def _read_report(out: Path, name: str) -> dict:
    path = out / f"{name}.json"
    if not path.exists():
        return {"ok": False, "error": "no report written (killed?)"}
    return json.loads(path.read_text())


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
        self.scenario = scenario
        self.out = Path(options.out) if options.out else _default_out(scenario.scenario.name)
        try:  # a clear error before anything starts, not a traceback from a child
            self.out.mkdir(parents=True, exist_ok=True)
            probe = self.out / ".write-test"
            probe.write_bytes(b"ok")
            probe.unlink()
        except OSError as exc:
            raise BenchError(f"cannot write the run directory {self.out}: {exc.strerror or exc}") from None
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
        self.launcher_events: list[dict] = []  # what the launcher itself saw (a process dying)
        self.launcher = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.started = time.monotonic()
        self.key = None
        if options.key_file:
            from hil.io.keys import read_key

            self.key = read_key(options.key_file)

    def address(self, name: str) -> tuple[str, int]:
        return ("127.0.0.1", self.ports[name])

    def start(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        names = (
            ("recorder", "bridge", "controller", "plant")
            if self.options.record
            else ("bridge", "controller", "plant")
        )
        plan = cpu_plan(self.options.pin)
        if _stand_in(self.options):
            command = _command("vehicle", self.options, self.ports, self.out)
            self._spawn("vehicle", command, plan.get("bridge"), env)
        for i, link in enumerate(self.proxied):
            name = f"netem-{link}"
            receiver = LINKS[link][1]
            command = [
                sys.executable,
                "-m",
                "netem_proxy.proxy",
                "--listen",
                f"127.0.0.1:{self.ports[name]}",
                "--forward",
                f"127.0.0.1:{self.ports[receiver]}",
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

    def control(self, code: ControlCode, seq: int = 0) -> None:
        self.launcher.sendto(
            encode(MessageType.CONTROL, seq, 0, 0, code=code, key=self.key), self.address("plant")
        )

    @property
    def mcap_path(self) -> Path:
        return Path(self._mcap) if self._mcap else self.out.with_suffix(".mcap")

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
        for name, proc in self.procs.items():
            if proc.poll() is None:
                if name == "vehicle" or name.startswith("netem-"):  # let them write their reports
                    proc.terminate()
                    try:
                        proc.wait(3)
                        continue
                    except subprocess.TimeoutExpired:
                        pass
                proc.kill()
                proc.wait(5)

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
        netem = self.stop_proxies()
        vehicle = self.procs.get("vehicle")
        if vehicle is not None and vehicle.poll() is None:
            vehicle.terminate()
            try:
                vehicle.wait(10)
            except subprocess.TimeoutExpired:
                vehicle.kill()
        for name in PROCESSES:
            proc = self.procs.get(name)
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait(5)
        reports = {name: _read_report(self.out, name) for name in PROCESSES}
        for name in PROCESSES:
            reports[name]["exit_code"] = self.procs[name].returncode if name in self.procs else None
        summary = summarise(self.scenario, self.options, reports, self.out)
        summary["events"] += self.launcher_events
        summary["wall_time_s"] = time.monotonic() - self.started
        if (self.out / "vehicle.json").exists():
            summary["vehicle"] = json.loads((self.out / "vehicle.json").read_text())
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
        (self.out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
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
            }
            (self.out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
        self.kill()
        self.launcher.close()
        return summary


def run_bench(options: BenchOptions, log=print) -> dict:
    """Run the processes; return the summary (raises :class:`BenchError` if one failed).

    SIGINT or SIGTERM during the run stops it the normal way: the plant is told to stop, the
    peers and the recorder finish, the MCAP file is closed properly. ``summary["interrupted"]``
    names the signal.
    """
    bench = Bench(options)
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
        (bench.out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    if bench.failure:
        raise BenchError(bench.failure)
    recording = summary.get("recording") or {}
    if recording.get("write_error") or recording.get("exit_code", 0) != 0:
        reason = (
            recording.get("write_error")
            or recording.get("error")
            or f"exit code {recording.get('exit_code')}"
        )
        raise BenchError(
            f"the recorder could not write the log: {reason}. The run itself completed "
            f"({summary['steps']} steps; summary in {bench.out}/summary.json)"
        )
    bad = [n for n in PROCESSES if summary["processes"][n]["exit_code"] != 0]
    if bad:
        name = bad[0]
        p = summary["processes"][name]
        raise BenchError(
            f"{name} exited with code {p['exit_code']}: {p['error']}\n" + _log_tail(bench.out, name)
        )
    return summary


def _wait_ready(procs: dict[str, subprocess.Popen], out: Path, timeout_s: float) -> None:
    pending = dict(procs)
    deadline = time.monotonic() + timeout_s
    while pending:
        for name, proc in list(pending.items()):
            if proc.poll() is not None:
                raise BenchError(
                    f"{name} exited before it was ready (code {proc.returncode}):\n{_log_tail(out, name)}"
                )
        streams = {proc.stdout: name for name, proc in pending.items() if proc.stdout is not None}
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise BenchError(f"not ready after {timeout_s:.0f} s: {', '.join(pending)}")
        readable, _, _ = select.select(list(streams), [], [], min(remaining, 0.5))
        for stream in readable:
            line = stream.readline()
            if line.startswith("READY"):
                pending.pop(streams[stream])


def _supervise(procs, bench: Bench, duration_s: float, options: BenchOptions) -> str | None:
    """Wait for the plant to finish. If a peer dies first, give the others a second to notice it
    by themselves (their watchdogs and failsafes are part of what a run shows), then stop the
    plant and name the peer. A dead recorder is recorded; the run goes on without a log."""
    limit = time.monotonic() + duration_s * (50.0 if options.mode == "lockstep" else 3.0) + 60.0
    failure = None
    stop_at = None
    plant = procs["plant"]
    recorder_seen_dead = False
    while plant.poll() is None:
        for name in ("controller", "bridge"):
            code = procs[name].poll()
            if code is not None and code != 0 and failure is None:
                failure = f"{name} died during the run (exit code {code})"
                bench.launcher_events.append(
                    {
                        "kind": f"{name}_died",
                        "process": "launcher",
                        "exit_code": code,
                        "wall_time_ns": time.time_ns(),
                        "sim_time_s": None,
                    }
                )
                stop_at = time.monotonic() + 1.0
        recorder = procs.get("recorder")
        if recorder is not None and not recorder_seen_dead and recorder.poll() is not None:
            recorder_seen_dead = True
            bench.launcher_events.append(
                {
                    "kind": "recorder_died",
                    "process": "launcher",
                    "exit_code": recorder.returncode,
                    "wall_time_ns": time.time_ns(),
                    "sim_time_s": None,
                }
            )
        if stop_at is not None and time.monotonic() > stop_at:
            bench.control(ControlCode.STOP, seq=1)
            stop_at = None
        if time.monotonic() > limit:
            failure = failure or "the plant did not finish in time"
            plant.kill()
            break
        time.sleep(0.01)
    for name in ("controller", "bridge"):
        try:
            procs[name].wait(10)
        except subprocess.TimeoutExpired:
            procs[name].kill()
            failure = failure or f"{name} did not stop when told to"
    return failure
