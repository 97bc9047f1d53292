"""`hil run`: launch plant server, controller client and servo bridge on loopback, run, summarise.

The launcher picks free loopback ports, starts the three processes (each its own Python
process, exactly as ``hil plant`` / ``hil controller`` / ``hil bridge`` would run on three
hosts), waits until each says ``READY``, sends ``START`` to the plant, and waits for the run to
end. If a process dies, the launcher stops the others and names the one that died and why.

The summary merges the three reports (``DIR/{plant,controller,bridge}.json``) with the tracking
metrics computed from the logged arrays (``DIR/*.npz``) by the same :func:`hil.metrics.compute_metrics`
as the in-process simulator.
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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hil.metrics import compute_metrics, outside_bound
from hil.protocol import ControlCode, MessageType, encode
from hil.realtime import PEER_TIMEOUT_MS, STALL_MS, check_time_scale, torque_age_ms
from hil.scenario import build_fault_schedule, build_reference, cases, load_scenario
from hil.simulator import SimulationResult, model_mismatch_disturbance

PROCESSES = ("plant", "controller", "bridge")
MODULES = {
    "plant": "plant_server.server",
    "controller": "controller_client.client",
    "bridge": "servo_bridge.bridge",
    "recorder": "hil.recorder",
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
        from hil.netem import NetemError, parse  # noqa: PLC0415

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
        """:func:`hil.realtime.check_time_scale` for the whole bench, before anything starts."""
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


def _destination(link: str, ports: dict[str, int]) -> str:
    """Where the sender of ``link`` sends: the receiver, or the link's netem proxy."""
    return f"127.0.0.1:{ports.get('netem-' + link, ports[LINKS[link][1]])}"


def _command(name: str, options: BenchOptions, ports: dict[str, int], out: Path) -> list[str]:
    addr = {k: f"127.0.0.1:{v}" for k, v in ports.items()}
    poll = options.poll or (
        "busy" if options.mode == "lockstep" else ("block" if name == "plant" else "expect")
    )
    common = ["--scenario", options.scenario, "--out", str(out), "--poll", poll]
    if options.key_file:
        common += ["--key-file", str(options.key_file)]
    if options.duration:
        common += ["--duration", str(options.duration)]
    if options.rate:
        common += ["--rate", str(options.rate)]
    if options.time_scale != 1.0 and name != "recorder":
        common += ["--time-scale", repr(float(options.time_scale))]
    if name == "recorder":
        mcap = options.mcap or str(out.with_suffix(".mcap"))
        args = ["--bind", addr["recorder"], "--mcap", mcap, "--rerun", options.rerun, "--run-dir", str(out)]
        if options.controller:
            args += ["--controller", options.controller]
        if options.smdo:
            args += ["--smdo", options.smdo]
        common = [c for c in common if c not in ("--poll", poll)]
        return [sys.executable, "-m", MODULES[name], *common, *args]
    if options.record:
        common += ["--recorder", addr["recorder"]]
    if name == "plant":
        args = [
            "--bind",
            addr["plant"],
            "--controller",
            _destination("state", ports),
            "--notify",
            addr["controller"],
            addr["bridge"],
            "--mode",
            options.mode,
            "--timer",
            options.timer,
            "--overrun-policy",
            options.overrun_policy,
            "--max-overruns",
            str(options.max_overruns),
            "--watchdog-ms",
            str(options.watchdog_ms),
            "--failsafe",
            options.failsafe,
        ]
        if options.plant_model:
            args += ["--plant-model", options.plant_model]
    elif name == "controller":
        args = ["--bind", addr["controller"], "--bridge", _destination("command", ports)]
        if options.controller:
            args += ["--controller", options.controller]
        if options.smdo:
            args += ["--smdo", options.smdo]
    else:
        args = [
            "--bind",
            addr["bridge"],
            "--plant",
            _destination("delivered", ports),
            "--backend",
            options.backend,
        ]
        if options.backend == "mavlink":
            args += ["--device", f"udpout:127.0.0.1:{ports['vehicle']}", "--vehicle", options.vehicle]
            if options.mode == "lockstep":
                args += ["--lockstep"] + (["--sim-clock"] if options.fake_vehicle else [])
        steps = options.netem_specs().get("command")
        if steps is not None and steps.steps is not None:
            args += ["--delay-steps", str(steps.steps)]
    return [sys.executable, "-m", MODULES[name], *common, *args, *options.extra.get(name, [])]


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
            from servo_bridge.vehicle import load_vehicle  # noqa: PLC0415

            load_vehicle(options.vehicle)  # a bad vehicle file is a clear error before anything starts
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
            from hil.keys import read_key  # noqa: PLC0415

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
        if self.options.backend == "mavlink" and self.options.fake_vehicle:
            command = [
                sys.executable,
                "-m",
                "servo_bridge.fake_vehicle",
                "--device",
                f"udpin:127.0.0.1:{self.ports['vehicle']}",
                "--vehicle",
                self.options.vehicle,
                "--report",
                str(self.out / "vehicle.json"),
                *(["--clock", "sim"] if self.options.mode == "lockstep" else []),
                *self.options.vehicle_args,
            ]
            self._spawn("vehicle", command, plan.get("bridge"), env)
        for i, link in enumerate(self.proxied):
            name = f"netem-{link}"
            receiver = LINKS[link][1]
            command = [
                sys.executable,
                "-m",
                "hil.netem",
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
            stderr=open(self.out / f"{name}.stderr", "w"),  # noqa: SIM115  (lives as long as the process)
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
        streams = {proc.stdout: name for name, proc in pending.items()}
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


def _by_step(steps: np.ndarray, values: np.ndarray, n: int, fill=np.nan) -> np.ndarray:
    """Spread per-message rows onto plant steps 0..n-1 (holding the last value over gaps)."""
    shape = (n,) + values.shape[1:]
    out = np.full(shape, fill, dtype=float)
    if len(steps):
        valid = steps < n
        out[steps[valid]] = values[valid]
        # hold the previous value over steps with no message
        for k in range(1, n):
            if np.isnan(out[k]).any():
                out[k] = out[k - 1]
    return np.nan_to_num(out, nan=0.0)


def tracking_result(
    scenario, out: Path, controller: str, observer: bool, plant_model: str
) -> SimulationResult | None:
    """Rebuild a :class:`SimulationResult` from the run's logged arrays (ground truth from the plant)."""
    try:
        plant = np.load(out / "plant.npz")
        ctrl = np.load(out / "controller.npz")
    except FileNotFoundError:
        return None
    n = len(plant["step"])
    if n == 0:
        return None
    h = scenario.scenario.step_s
    time_s = np.arange(n) * h
    truth = plant["truth"]
    reference = build_reference(scenario)
    reference.reset()
    ref = np.array([reference.sample(t).attitude for t in time_s])
    reference.reset()
    ref_rate = np.array([reference.sample(t).rate for t in time_s])
    steps = ctrl["step"].astype(int) if len(ctrl["step"]) else np.zeros(0, int)
    commanded = _by_step(steps, ctrl["torque"], n) if len(steps) else np.zeros((n, 3))
    estimate = _by_step(steps, ctrl["estimate"], n) if len(steps) else np.zeros((n, 3))
    bound = _by_step(steps, ctrl["bound"], n, fill=-1.0) if len(steps) else np.full((n, 3), -1.0)
    breached = (
        _by_step(steps, ctrl["breached"].astype(float), n, fill=0.0) > 0.5
        if len(steps)
        else np.zeros((n, 3), bool)
    )
    schedule = build_fault_schedule(scenario)
    eta_bias = [schedule.at(t) for t in time_s]
    applied = plant["applied"]
    disturbance = plant["disturbance"]
    if plant_model == "second_order":
        lumped = applied - commanded + disturbance
    else:
        inertia = scenario.plant_inertia() * scenario.plant.controller_inertia_scale
        lumped = model_mismatch_disturbance(truth[:, 1], commanded, inertia, h)
    law_bound = np.where(bound[:, 0] >= 0, bound[:, 0], np.nan)
    return SimulationResult(
        scenario=scenario.scenario.name,
        controller=controller,
        observer=observer,
        time=time_s,
        attitude=truth[:, 0],
        rate=truth[:, 1],
        reference=ref,
        reference_rate=ref_rate,
        commanded_torque=commanded,
        delivered_torque=applied,
        disturbance_torque=disturbance,
        lumped_disturbance=lumped,
        disturbance_estimate=estimate,
        law_bound=law_bound,
        breached=breached,
        efficiency=np.array([e for e, _ in eta_bias]),
        bias=np.array([b for _, b in eta_bias]),
    )


def _link(sent: int, receiver: dict | None) -> dict:
    """One link's accounting: ``sent == received + dropped`` (without duplicates).

    ``dropped`` is every datagram that never arrived: the gaps in the receiver's sequence numbers,
    plus ``dropped_at_end``, the ones sent after the last one received. The receiver cannot tell
    whether those were lost or still in flight when it stopped (a host stall at the end of a run).
    """
    receiver = receiver or {}
    last_seq = receiver.get("last_seq")
    at_end = max(0, int(sent) - (last_seq + 1 if last_seq is not None else 0))
    return {
        "sent": int(sent),
        "received": int(receiver.get("received", 0)),
        "rejected": int(receiver.get("rejected", 0)),
        "dropped": int(receiver.get("lost", 0)) + at_end,  # never arrived
        "dropped_at_end": at_end,  # of those: sent after the last one received (lost or in flight)
        "discarded": int(receiver.get("dropped", 0)),  # arrived, valid, not used (stale, duplicate, ...)
        "transit_us": receiver.get("transit_us"),
        "rejected_by_reason": receiver.get("rejected_by_reason", {}),
        "discarded_by_reason": receiver.get("dropped_by_reason", {}),
    }


def longest_stall_ms(summary: dict) -> float | None:
    """The longest stall of the loop (ms of simulated time), from the plant's three clocks.

    Lateness shows a stall of the plant; loop latency one in the answer to a state; the torque's
    age a stall of the controller or the bridge, which then answers only the newest state, so its
    loop latency looks short. ``None`` when none of them was measured.
    """
    figures = [
        (summary.get("lateness_us") or {}).get("max"),
        (summary.get("loop_latency_us") or {}).get("max"),
        (summary.get("torque_age_ms") or {}).get("max"),
    ]
    # lateness and loop latency are wall time; at a time scale s, a wall stall of T is s T of
    # simulated time, which is what the controller sees (the torque's age is in simulated time)
    wall = summary.get("time_scale") or 1.0
    scale = (1e-3 * wall, 1e-3 * wall, 1.0)
    values = [v * k for v, k in zip(figures, scale, strict=True) if v is not None]
    return max(values) if values else None


STALL_RECOVERY_S = 0.5
"""How long after a stall time outside the bound is put down to it. On a breach the funnel opens
and closes again at its own rate; in the demo the error was back inside within 0.3 s of a 38 ms
stall (docs/bench.md). A stated window, not a fit: the summary reports both figures."""


def stall_steps(out: Path, step_s: float, time_scale: float = 1.0) -> np.ndarray | None:
    """Per step: did the loop stall for ``STALL_MS`` or more (simulated time) at this step?

    The plant's three clocks per step, as :func:`longest_stall_ms` takes their maxima: the
    lateness of the step, the loop latency of its state, and the age of its torque."""
    try:
        plant = np.load(out / "plant.npz")
    except FileNotFoundError:
        return None
    wall_ms = 1e-6 * time_scale  # ns of wall time -> ms of simulated time
    clocks = np.vstack(
        [
            plant["lateness_ns"] * wall_ms,
            plant["loop_latency_ns"] * wall_ms,
            torque_age_ms(plant["applied_step"], step_s),
        ]
    )
    return np.nan_to_num(clocks, nan=0.0).max(axis=0) >= STALL_MS


def stall_attribution(outside: np.ndarray, out: Path, step_s: float, time_scale: float = 1.0) -> dict:
    """How much of the time outside the bound followed a stall (within ``STALL_RECOVERY_S``).

    ``stalls``: episodes of consecutive stalled steps. ``time_outside_bound_after_stall_s``: the
    time outside the bound at steps within the window after a stalled step. The rest is the
    controller's own (or the plant's), with the loop running on time."""
    stalled = stall_steps(out, step_s, time_scale)
    if stalled is None or len(stalled) != len(outside):
        return {"stalls": None, "time_outside_bound_after_stall_s": None, "time_after_stall_s": None}
    window = int(round(STALL_RECOVERY_S / step_s))
    steps = np.arange(len(stalled))
    last = np.maximum.accumulate(np.where(stalled, steps, -1))  # the last stalled step so far
    after = (last >= 0) & (steps - last <= window)
    episodes = int(np.count_nonzero(stalled[1:] & ~stalled[:-1]) + (1 if len(stalled) and stalled[0] else 0))
    return {
        "stalls": episodes,
        "time_outside_bound_after_stall_s": float(np.count_nonzero(outside & after) * step_s),
        # how much of the run those windows cover: with many stalls, most of it, and the split
        # above then says little
        "time_after_stall_s": float(np.count_nonzero(after) * step_s),
    }


def summarise(scenario, options: BenchOptions, reports: dict, out: Path) -> dict:
    plant, ctrl, bridge = reports["plant"], reports["controller"], reports["bridge"]
    controller, observer = cases(scenario)[0]
    controller = ctrl.get("controller", options.controller or controller)
    observer = ctrl.get("smdo", observer)
    links = {
        "state": _link(plant.get("links", {}).get("state_sent", 0), ctrl.get("links", {}).get("state")),
        "command": _link(
            ctrl.get("links", {}).get("command_sent", 0), bridge.get("links", {}).get("command")
        ),
        "delivered": _link(
            bridge.get("links", {}).get("delivered_sent", 0), plant.get("links", {}).get("delivered")
        ),
    }
    model = plant.get("plant_model") or options.plant_model or scenario.plant.model
    result = tracking_result(scenario, out, controller, observer, model)
    tracking = None
    if result is not None:
        short = scenario.with_duration(len(result.time) * scenario.scenario.step_s)
        tracking = compute_metrics(short, result)
        if plant.get("mode") == "realtime":
            tracking.update(
                stall_attribution(
                    outside_bound(short, result),
                    out,
                    scenario.scenario.step_s,
                    plant.get("time_scale") or 1.0,
                )
            )
    events = [dict(e, process=name) for name in PROCESSES for e in reports[name].get("events", [])]
    steps = plant.get("steps", 0)
    summary = {
        "scenario": scenario.scenario.name,
        "mode": plant.get("mode", options.mode),
        "rate_hz": plant.get("rate_hz"),
        "time_scale": plant.get("time_scale"),
        "plant_model": plant.get("plant_model"),
        "controller": controller,
        "smdo": observer,
        "servo_backend": bridge.get("backend"),
        "steps": steps,
        "overruns": plant.get("overruns"),
        "overrun_fraction": (plant.get("overruns", 0) / steps) if steps else None,
        "skipped_periods": plant.get("skipped_periods"),
        "missed_frames": plant.get("missed_frames"),
        "lateness_us": plant.get("lateness_us"),
        "execution_us": plant.get("execution_us"),
        "loop_latency_us": plant.get("loop_latency_us"),
        "torque_age_ms": plant.get("torque_age_ms"),
        "controller_compute_us": ctrl.get("compute_us"),
        "applied_from_same_step": plant.get("applied_from_same_step"),
        "links": links,
        "tracking": tracking,
        "failsafe_events": [e for e in events if e["kind"] in ("watchdog", "missed_frame", "overrun_limit")],
        "events": events,
        "processes": {
            n: {
                "exit_code": reports[n].get("exit_code"),
                "ok": reports[n].get("ok"),
                "error": reports[n].get("error"),
                "rss_mb_at_ready": reports[n].get("rss_mb_at_ready"),
                "rss_mb_at_end_of_run": reports[n].get(
                    "rss_mb_before_save"
                ),  # before the arrays are read back
            }
            for n in PROCESSES
        },
        "final_lateness_us": plant.get("final_lateness_us"),
        "drift_us": plant.get("drift_us"),
        "run_dir": str(out),
    }
    summary["longest_stall_ms"] = longest_stall_ms(summary) if summary["mode"] == "realtime" else None
    return summary


def print_summary(summary: dict, log=print) -> None:
    def pct(d):
        if not d or all(v is None for v in d.values()):
            return "n/a"
        return " ".join(f"{k} {v:.0f}" for k, v in d.items() if v is not None)

    log(
        f"  mode {summary['mode']}, {summary['rate_hz']:g} Hz"
        + (
            f" at time scale {summary['time_scale']:g}"
            if summary.get("time_scale") not in (None, 1.0)
            else ""
        )
        + f", {summary['steps']} steps, "
        f"{summary['overruns']} overruns, {summary['missed_frames']} missed frames"
    )
    log(f"  lateness (us):       {pct(summary['lateness_us'])}")
    log(f"  execution (us):      {pct(summary['execution_us'])}")
    log(f"  loop latency (us):   {pct(summary['loop_latency_us'])}")
    log(f"  torque age (ms):     {pct(summary.get('torque_age_ms'))}")
    for name, link in summary["links"].items():
        log(
            f"  link {name:10s} sent {link['sent']} received {link['received']} dropped {link['dropped']} "
            f"rejected {link['rejected']} discarded {link['discarded']}"
        )
    t = summary.get("tracking")
    if t:

        def g(key):
            v = t.get(key)
            return "n/a" if v is None else f"{v:.3g}"

        after_stall = ""
        if t.get("stalls"):
            after_stall = (
                f" ({g('time_outside_bound_after_stall_s')} s of it within {STALL_RECOVERY_S:g} s after "
                f"one of {t['stalls']} stalls of {STALL_MS:g} ms or more; those windows cover "
                f"{g('time_after_stall_s')} s of the run)"
            )
        log(
            f"  tracking: peak |e| {g('peak_error_rad')} rad, after onset {g('peak_error_after_onset_rad')}, "
            f"RMS after Tf {g('rms_error_after_tf_rad')}, outside bound {g('time_outside_bound_s')} s"
            + after_stall
        )
    stall = summary.get("longest_stall_ms")
    if stall is not None and stall >= STALL_MS:
        log(
            f"  host stall: the loop stalled for up to {stall:.0f} ms (the worst of lateness, loop latency "
            f"and torque age; from {STALL_MS:g} ms the bound can be lost, docs/latency.md): "
            "the tracking figures include it"
        )
    log(f"  failsafe events: {len(summary['failsafe_events'])}; run directory {summary['run_dir']}")
    rec = summary.get("recording")
    if rec:
        total = sum((rec.get("messages") or {}).values())
        log(f"  MCAP: {rec['mcap']} ({total} messages); Rerun: {rec['rerun']}")
