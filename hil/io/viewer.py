"""Live Rerun streaming and replay: one logger for both, with a blueprint for a controls engineer.

:class:`RerunLogger` takes decoded bench messages (STATE, COMMAND, DELIVERED, TIMING with their
receive and send times) and plots each stream as it arrives: a series is drawn from the one
message that carries it, so a lost or skipped datagram of another stream never hides it. Only
the derived series join two streams by step: the tracking error (STATE and COMMAND) and the true
disturbance (all three). Scalars go out in batches (``rr.send_columns``) every ``flush_s``. Both
timelines are kept, ``sim_time`` (the step's simulation time, the one the blueprint shows) and
``wall_time`` (when the recorder received it). Entities, each a series of its own:

- ``/attitude/{axis}/measured`` (STATE), ``/attitude/{axis}/reference`` (COMMAND);
- ``/error/{axis}/e`` (STATE - COMMAND), ``/error/{axis}/bound`` (+F, -F; COMMAND): the error
  inside its funnel, SPEC (26);
- ``/torque/{axis}/commanded`` (COMMAND), ``/torque/{axis}/delivered`` (DELIVERED);
- ``/disturbance/{axis}/estimate`` (COMMAND, the SMDO's ``D_hat``), ``/disturbance/{axis}/true``:
  ``tau_c - tau + tau_d``, the fault torque plus the noise, SPEC 3; on the 9-DOF plant the model
  mismatch comes on top, and it is not in this series;
- ``/faults/{axis}/eta`` and ``/faults/{axis}/bias`` (DELIVERED), in separate plots: ``eta`` is
  in [0, 1], the bias tens of thousands of N m;
- ``/timing`` (lateness, execution, loop latency; us), ``/links/{link}`` (transit; us);
- ``/brakes`` (TIMING: the left and right brake deflections, 0 to 1, and right minus left);
- ``/world/parafoil``, ``/world/substage`` (3-D poses at ``pose_hz``, whatever the plot rate);
- ``/events``: a text log of the fault segments and the processes' events, at their sim time.

The torque and disturbance plots show the run from ``transient_s`` on, so that the start-up
transient (1e6 N m and more while the funnel closes) does not flatten the rest; the attitude and
error plots show all of it. :func:`save_blueprints` writes the blueprint files shipped in
``docs/rerun/`` for opening a ``.rrd`` or a run's MCAP directly in a viewer.

Sinks (``mode``): ``auto`` connects to a viewer on the default port if one listens, else saves an
``.rrd``; ``connect[=URL]``; ``serve-web`` (:class:`WebViewer`: a ``rerun --serve-web`` process
bound to 127.0.0.1 unless told otherwise, which keeps the data until it is stopped);
``save=PATH``; ``off``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.parse
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hil import AXES
from hil.io.protocol import MessageType, named

if TYPE_CHECKING:  # imported where used: a run without a viewer never loads rerun
    import rerun as rr
    import rerun.blueprint as rrb

APPLICATION_ID = "parafoil-hil"
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
TRANSIENT_S = 1.0  # the torque and disturbance plots start here (sim time)
LINKS = ("state", "command", "delivered")
BLUEPRINT_DIR = Path(__file__).resolve().parents[2] / "docs" / "rerun"


def viewer_listening(host: str = "127.0.0.1", port: int = 9876, timeout: float = 0.2) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def blueprint(axes: tuple[str, ...] = ("yaw",), transient_s: float = TRANSIENT_S) -> rrb.Blueprint:
    """The panels of a run: per plotted axis, attitude, error in its funnel, torque, disturbance,
    ``eta`` and bias; the 3-D view, link transit, step timing and the event log; on ``sim_time``."""
    import rerun.blueprint as rrb

    after_transient = rrb.VisibleTimeRange(
        "sim_time",
        start=rrb.TimeRangeBoundary.absolute(seconds=transient_s),
        end=rrb.TimeRangeBoundary.infinite(),
    )

    def series(root: str, name: str, **settings) -> list[rrb.TimeSeriesView]:
        return [rrb.TimeSeriesView(origin=f"/{root}/{a}", name=f"{name} ({a})", **settings) for a in axes]

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                *series("attitude", "attitude vs reference (rad)"),
                *series("error", "tracking error in ±F(t) (rad)"),
                *series("torque", f"commanded vs delivered torque (N m), from {transient_s:g} s",
                        time_ranges=after_transient),
                *series("disturbance", f"true vs estimated disturbance (N m), from {transient_s:g} s",
                        time_ranges=after_transient),
            ),
            rrb.Vertical(
                rrb.Spatial3DView(origin="/world", name="canopy and substage (NED)"),
                *(rrb.TimeSeriesView(origin=f"/faults/{a}/eta", name=f"efficiency eta ({a})",
                                     axis_y=rrb.ScalarAxis(range=(-0.05, 1.05))) for a in axes),
                *(rrb.TimeSeriesView(origin=f"/faults/{a}/bias", name=f"bias T'_e ({a}, N m)") for a in axes),
                rrb.TimeSeriesView(origin="/links", name="link transit (us)"),
                rrb.TimeSeriesView(origin="/timing", name="step timing (us)"),
                rrb.TimeSeriesView(origin="/brakes", name="brake deflections (0 to 1)"),
                rrb.TextLogView(origin="/events", name="events"),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="sim_time"),
        collapse_panels=True,
    )  # fmt: skip


MCAP_APPLICATION_ID = "parafoil-hil-mcap"  # what `rerun mcap convert --application-id` is given


def mcap_blueprint(axis: str = "yaw") -> rrb.Blueprint:
    """Plots of a run's MCAP converted by Rerun's own importer (``rerun mcap convert
    --application-id parafoil-hil-mcap``): its entities are the topics, each protobuf message one
    struct component, plotted here field by field (a component mapping with a selector such as
    ``.attitude.z``), on the importer's ``message_log_time`` timeline. The importer draws no
    geometry for the poses and no text for the events: for those, ``hil replay``."""
    import rerun as rr
    import rerun.blueprint as rrb
    from rerun.blueprint.encodings import VisualizerComponentMapping

    def plot(
        topic: str, schema: str, title: str, *fields: str, parts: str = "", **settings
    ) -> rrb.TimeSeriesView:
        """One series per field: its component of ``axis``, or each of ``parts`` (e.g. ``"xyz"``)."""
        chosen = parts or "xyz"[AXES.index(axis)]
        lines = [
            rr.SeriesLines(names=[f"{name}.{part}" if parts else name]).visualizer(
                mappings=[
                    VisualizerComponentMapping(
                        "Scalars:scalars",
                        "SourceComponent",
                        source_component=f"parafoil_hil.{schema}:message",
                        selector=f".{name}.{part}",
                    )
                ]
            )
            for name in fields
            for part in chosen
        ]
        shown = "" if parts else f" ({axis})"
        return rrb.TimeSeriesView(
            origin=topic, contents=topic, name=f"{title}{shown}", overrides={topic: lines}, **settings
        )

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                plot("/plant/state", "State", "attitude (rad), /plant/state", "attitude"),
                plot("/controller/command", "Command", "reference and bound (rad), /controller/command",
                     "reference", "bound"),
                plot("/controller/command", "Command", "commanded torque (N m)", "torque"),
                plot("/bridge/delivered", "Delivered", "delivered torque (N m)", "delivered"),
            ),
            rrb.Vertical(
                plot("/bridge/delivered", "Delivered", "efficiency eta", "efficiency",
                     axis_y=rrb.ScalarAxis(range=(-0.05, 1.05))),
                plot("/bridge/delivered", "Delivered", "bias T'_e (N m)", "bias"),
                plot("/plant/timing", "Timing", "step timing (us): x lateness, y execution, z loop latency",
                     "timing", parts="xyz"),
                plot("/plant/timing", "Timing", "brake deflections: x left, y right, z right - left",
                     "brakes", parts="xyz"),
            ),
        ),
        rrb.TimePanel(timeline="message_log_time"),
        collapse_panels=True,
    )  # fmt: skip


def save_blueprints(directory: Path = BLUEPRINT_DIR) -> list[Path]:
    """Write the blueprint files for opening a run without ``hil``: ``parafoil-hil.rbl`` (yaw) and
    ``parafoil-hil-3axes.rbl`` for a run's ``.rrd`` (``rerun RUN.rrd docs/rerun/parafoil-hil.rbl``),
    ``parafoil-hil-mcap.rbl`` for its MCAP converted by Rerun (:func:`mcap_blueprint`)."""
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for axes, name in ((("yaw",), "parafoil-hil.rbl"), (AXES, "parafoil-hil-3axes.rbl")):
        path = directory / name
        blueprint(axes).save(APPLICATION_ID, str(path))
        written.append(path)
    path = directory / "parafoil-hil-mcap.rbl"
    mcap_blueprint().save(MCAP_APPLICATION_ID, str(path))
    return [*written, path]


def _free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
            return True
        except OSError:
            return False


def _a_free_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _rerun_command() -> list[str]:
    """The rerun binary itself where rerun-sdk bundles it (its ``rerun`` script would run it as a
    child of its own, which outlives a signal to the script), else the script."""
    try:
        import rerun_cli

        binary = Path(rerun_cli.__file__).parent / "rerun"
        if binary.exists():
            return [str(binary)]
    except ImportError:
        pass
    beside = Path(sys.executable).parent / "rerun"
    found = str(beside) if beside.exists() else shutil.which("rerun")
    return [found] if found else [sys.executable, "-m", "rerun"]


def _die_with_parent() -> None:
    """In the child, before it runs: the kernel sends it SIGTERM when its parent dies (Linux
    PR_SET_PDEATHSIG), so a served viewer never outlives the command that started it."""
    import ctypes
    import signal

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass


@dataclass
class WebViewer:
    """A ``rerun --serve-web`` process: a gRPC server that buffers what is logged to it (up to
    ``memory_limit``) and an HTTP server for the web viewer. It keeps the data after the logging
    process has finished, until :meth:`stop`; ``url`` opens the viewer on that data."""

    proc: subprocess.Popen
    host: str
    grpc_port: int
    web_port: int

    @property
    def grpc_url(self) -> str:
        return f"rerun+http://{self.host}:{self.grpc_port}/proxy"

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.web_port}/?url={urllib.parse.quote(self.grpc_url, safe='')}"

    @classmethod
    def start(
        cls,
        host: str = "127.0.0.1",
        grpc_port: int = 9876,
        web_port: int = 9090,
        memory_limit: str = "2GiB",
        timeout_s: float = 30.0,
    ) -> WebViewer:
        """Start the servers on ``host`` (the given ports, or free ones if they are taken)."""
        grpc_port = grpc_port if _free(host, grpc_port) else _a_free_port(host)
        web_port = web_port if _free(host, web_port) else _a_free_port(host)
        command = [*_rerun_command(), "--serve-web", "--bind", host, "--port", str(grpc_port),
                   "--web-viewer-port", str(web_port), "--server-memory-limit", memory_limit]  # fmt: skip
        proc = subprocess.Popen(
            command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
            start_new_session=True,  # Ctrl-C reaches the command that owns it, which stops it
            preexec_fn=_die_with_parent,  # and whatever ends that command (SIGTERM, SIGKILL) ends it
        )  # fmt: skip
        viewer = cls(proc, host, grpc_port, web_port)
        deadline = time.monotonic() + timeout_s
        while not (viewer_listening(host, web_port) and viewer_listening(host, grpc_port)):
            if proc.poll() is not None or time.monotonic() > deadline:
                viewer.stop()
                error = proc.stderr.read().decode(errors="replace")[-500:] if proc.stderr else ""
                raise RuntimeError(f"rerun --serve-web did not start on {host}: {error.strip()}")
            time.sleep(0.1)
        return viewer

    def stop(self) -> None:
        """End the servers (a second Ctrl-C while they stop kills them at once)."""
        # the whole process group: the `rerun` of a venv is a launcher that runs the real binary
        try:
            os.killpg(self.proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            return
        deadline = time.monotonic() + 5.0
        try:
            while time.monotonic() < deadline:
                self.proc.poll()
                os.killpg(self.proc.pid, 0)  # raises once every process of the group is gone
                time.sleep(0.05)
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        except KeyboardInterrupt:
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(5)


def open_stream(
    mode: str, rrd_path: Path, recording_id: str, axes: Iterable[str] = ("yaw",)
) -> tuple[rr.RecordingStream | None, str, WebViewer | None]:
    """A Rerun recording stream with its sink(s), or ``None`` for ``off``; returns (stream, where,
    the web viewer this started for ``serve-web[=HOST]``, which the caller stops)."""
    if mode == "off":
        return None, "off", None
    import rerun as rr

    stream = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
    bp = blueprint(tuple(axes))
    web = None
    if mode == "auto":
        mode = "connect" if viewer_listening() else f"save={rrd_path}"
    if mode.startswith("connect"):
        url = mode.partition("=")[2] or DEFAULT_URL
        stream.set_sinks(rr.GrpcSink(url), default_blueprint=bp)
        where = f"live to {url}"
    elif mode.startswith("serve-web"):
        web = WebViewer.start(host=mode.partition("=")[2] or "127.0.0.1")
        stream.set_sinks(rr.GrpcSink(web.grpc_url), default_blueprint=bp)
        where = f"web viewer on {web.url}"
    elif mode.startswith("save"):
        path = Path(mode.partition("=")[2] or rrd_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        stream.set_sinks(rr.FileSink(str(path)), default_blueprint=bp)
        where = f"saved to {path}"
    else:
        raise ValueError(
            f"unknown --rerun mode {mode!r}: connect[=URL] | serve-web[=HOST] | save=PATH | off | auto"
        )
    return stream, where, web


# Each plotted group: entity suffix (below /ROOT/AXIS) -> its series names.
SERIES = {
    "attitude/measured": ("measured",),
    "attitude/reference": ("reference",),
    "error/e": ("e",),
    "error/bound": ("+F", "-F"),
    "torque/commanded": ("commanded",),
    "torque/delivered": ("delivered",),
    "disturbance/estimate": ("estimate",),
    "disturbance/true": ("true",),
    "faults/eta": ("eta",),
    "faults/bias": ("bias",),
}


class RerunLogger:
    """Batches decoded messages into Rerun columns; the same for live runs and replays."""

    def __init__(
        self,
        stream: rr.RecordingStream | None,
        step_s: float,
        offsets: tuple[np.ndarray, np.ndarray],
        canopy_size: tuple[float, float, float] = (10.0, 30.0, 1.5),
        pose_hz: float = 50.0,
        scalar_hz: float = 100.0,
        axes: tuple[str, ...] = AXES,
    ) -> None:
        self.stream = stream
        self.h = step_s
        # Live plots at scalar_hz (every n-th step of each stream); the MCAP keeps every step.
        # Poses at pose_hz, on their own count. Only the scenario's axes are plotted.
        self.every = max(1, int(round(1.0 / (scalar_hz * step_s))))
        self.pose_every = max(1, int(round(1.0 / (pose_hz * step_s))))
        self.axes = [(AXES.index(a), a) for a in axes]
        self.offsets = offsets
        self.columns: dict[str, list[tuple[float, ...]]] = defaultdict(list)  # (sim_s, wall_ns, *values)
        self.pending: dict[int, dict[MessageType, np.ndarray]] = {}  # the joins' halves, by step
        self.logged_scalars = 0
        self.logged_poses = 0
        self.logged_events = 0
        if stream is not None:
            import rerun as rr

            self.rr = rr
            length, width, height = canopy_size
            rr.log("/world", rr.ViewCoordinates.RIGHT_HAND_Z_DOWN, static=True, recording=stream)
            rr.log("/world/parafoil/canopy", rr.Boxes3D(half_sizes=[[length / 2, width / 2, height / 2]],
                   colors=[[240, 120, 40]]), static=True, recording=stream)  # fmt: skip
            rr.log("/world/substage/body", rr.Boxes3D(half_sizes=[[4.0, 1.1, 1.1]], colors=[[180, 180, 200]]),
                   static=True, recording=stream)  # fmt: skip
            self._declare()

    def _declare(self) -> None:
        rr = self.rr
        for _, axis in self.axes:
            for group, names in SERIES.items():
                root, _, leaf = group.partition("/")
                rr.log(f"/{root}/{axis}/{leaf}", rr.SeriesLines(names=list(names)), static=True,
                       recording=self.stream)  # fmt: skip
        rr.log("/timing", rr.SeriesLines(names=["lateness", "execution", "loop latency"]), static=True,
               recording=self.stream)  # fmt: skip
        rr.log("/brakes", rr.SeriesLines(names=["left", "right", "right - left"]), static=True,
               recording=self.stream)  # fmt: skip
        for link in LINKS:
            rr.log(f"/links/{link}", rr.SeriesLines(names=[link]), static=True, recording=self.stream)

    def _add(self, entity: str, sim_s: float, wall_ns: int, values: Iterable[float]) -> None:
        self.columns[entity].append((sim_s, wall_ns, *values))

    def _per_axis(self, group: str, t: float, wall_ns: int, rows: Iterable[np.ndarray]) -> None:
        root, _, leaf = group.partition("/")
        columns = list(rows)
        for i, axis in self.axes:
            self._add(f"/{root}/{axis}/{leaf}", t, wall_ns, (float(c[i]) for c in columns))

    def message(self, kind: MessageType, step: int, values: np.ndarray, log_ns: int, send_ns: int) -> None:
        """One decoded wire message (values in the rows of ``FIELDS[kind]``): its own series now,
        and the joined ones once the other halves of its step have arrived."""
        t = step * self.h
        if kind == MessageType.STATE and step % self.pose_every == 0 and self.stream is not None:
            self._pose(t, log_ns, values)
        if step % self.every:
            return
        fields = named(kind, values)
        if kind == MessageType.TIMING:
            self._add("/timing", t, log_ns, [v if v >= 0 else np.nan for v in fields["timing"]])
            self._add("/brakes", t, log_ns, fields["brakes"])
            return
        self._add(f"/links/{kind.name.lower()}", t, log_ns, ((log_ns - send_ns) / 1e3,))
        if kind == MessageType.STATE:
            self._per_axis("attitude/measured", t, log_ns, [fields["attitude"]])
        elif kind == MessageType.COMMAND:
            bound = np.where(fields["bound"] >= 0, fields["bound"], np.nan)  # -1: the law has no bound
            self._per_axis("attitude/reference", t, log_ns, [fields["reference"]])
            self._per_axis("error/bound", t, log_ns, [bound, -bound])
            self._per_axis("torque/commanded", t, log_ns, [fields["torque"]])
            self._per_axis("disturbance/estimate", t, log_ns, [fields["disturbance_estimate"]])
        elif kind == MessageType.DELIVERED:
            self._per_axis("torque/delivered", t, log_ns, [fields["delivered"]])
            self._per_axis("faults/eta", t, log_ns, [fields["efficiency"]])
            self._per_axis("faults/bias", t, log_ns, [fields["bias"]])
        self._join(kind, step, t, log_ns, fields)

    def _join(self, kind: MessageType, step: int, t: float, log_ns: int, fields: np.ndarray) -> None:
        """The series of two or three streams: the error (STATE, COMMAND), the true disturbance
        (``tau_c - tau + tau_d``: DELIVERED, COMMAND, STATE)."""
        row = self.pending.setdefault(step, {})
        row[kind] = fields
        state, command = row.get(MessageType.STATE), row.get(MessageType.COMMAND)
        delivered = row.get(MessageType.DELIVERED)
        if state is not None and command is not None and kind in (MessageType.STATE, MessageType.COMMAND):
            self._per_axis("error/e", t, log_ns, [state["attitude"] - command["reference"]])
        if state is not None and command is not None and delivered is not None:
            true = delivered["delivered"] - command["torque"] + state["disturbance"]
            self._per_axis("disturbance/true", t, log_ns, [true])
            del self.pending[step]
        elif len(self.pending) > 2000:  # halves that will never be joined (a lost or skipped datagram)
            for old in sorted(self.pending)[:1000]:
                del self.pending[old]

    def event(self, kind: str, process: str, sim_time_s: float, detail: dict | str, wall_ns: int) -> None:
        """One event (a fault segment, a watchdog, a missed frame) in the ``/events`` text log."""
        if self.stream is None:
            return
        rr = self.rr
        text = detail if isinstance(detail, str) else json.dumps(detail, default=str)
        level = rr.TextLogLevel.INFO if process in ("scenario", "netem") else rr.TextLogLevel.WARN
        rr.set_time("sim_time", duration=sim_time_s, recording=self.stream)
        rr.set_time("wall_time", timestamp=wall_ns * 1e-9, recording=self.stream)
        rr.log("/events", rr.TextLog(f"{process}: {kind} {text}", level=level), recording=self.stream)
        self.logged_events += 1

    def _pose(self, t: float, log_ns: int, state: np.ndarray) -> None:
        from hil.io.telemetry import body_positions, quaternion

        rr = self.rr
        canopy, substage = body_positions(state, *self.offsets)
        state = named(MessageType.STATE, state)
        rr.set_time("sim_time", duration=t, recording=self.stream)
        rr.set_time("wall_time", timestamp=log_ns * 1e-9, recording=self.stream)
        for name, att, pos in (
            ("parafoil", state["attitude"], canopy),
            ("substage", state["substage_attitude"], substage),
        ):
            pose = rr.Transform3D(translation=pos, quaternion=rr.Quaternion(xyzw=quaternion(*att)))
            rr.log(f"/world/{name}", pose, recording=self.stream)
        rr.log(
            "/world/risers", rr.LineStrips3D([[canopy, state["position"], substage]]), recording=self.stream
        )
        self.logged_poses += 1

    def flush(self) -> None:
        if self.stream is None:
            self.columns.clear()
            return
        rr = self.rr
        for entity, rows in self.columns.items():
            if not rows:
                continue
            data = np.array(rows)
            rr.send_columns(
                entity,
                indexes=[
                    rr.TimeColumn("sim_time", duration=data[:, 0]),
                    rr.TimeColumn("wall_time", timestamp=data[:, 1] * 1e-9),
                ],
                columns=rr.Scalars.columns(scalars=data[:, 2:]),
                recording=self.stream,
            )
            self.logged_scalars += len(rows)
        self.columns.clear()

    def close(self) -> None:
        self.flush()
        if self.stream is not None:
            self.stream.flush()
            self.stream.disconnect()


if __name__ == "__main__":  # python -m hil.io.viewer: write the shipped blueprint files again
    for written in save_blueprints():
        print(written)
