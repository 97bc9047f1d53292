"""Live Rerun streaming and replay: one logger for both, with a blueprint for a controls engineer.

:class:`RerunLogger` takes decoded bench messages (STATE, COMMAND, DELIVERED, TIMING with their
receive and send times), joins them by step, and sends scalar columns in batches
(``rr.send_columns``) every ``flush_s``. Both timelines are kept: ``sim_time`` (the step's
simulation time) and ``wall_time`` (when the recorder received it). Entities:

- ``/attitude/{axis}`` (measured, reference);
- ``/error/{axis}`` (e, +F, -F): the error inside its funnel;
- ``/torque/{axis}`` (commanded, delivered);
- ``/disturbance/{axis}`` (true, estimate). True is ``tau_c - tau + tau_d``: the fault torque
  plus the noise, SPEC 3; on the 9-DOF plant the model mismatch comes on top, and it is not in
  this series;
- ``/faults/{axis}/eta``, ``/faults/{axis}/bias``;
- ``/timing`` (lateness, execution, loop latency; us), ``/links`` (transit per link; us);
- ``/world/parafoil``, ``/world/substage`` (3-D poses, decimated to ``pose_hz``).

Sinks (``mode``): ``auto`` connects to a viewer on the default port if one listens, else saves an
``.rrd``; ``connect[=URL]``; ``serve-web``; ``save=PATH``; ``off``.
"""

from __future__ import annotations

import socket
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hil import AXES
from hil.io.protocol import MessageType, named

if TYPE_CHECKING:  # imported where used: a run without a viewer never loads rerun
    import rerun as rr
    import rerun.blueprint as rrb

DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"


def viewer_listening(host: str = "127.0.0.1", port: int = 9876, timeout: float = 0.2) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def blueprint(axes: tuple[str, ...] = ("yaw",)) -> rrb.Blueprint:
    import rerun.blueprint as rrb

    def series(root: str, name: str) -> list[rrb.TimeSeriesView]:
        return [rrb.TimeSeriesView(origin=f"/{root}/{a}", name=f"{name} ({a})") for a in axes]

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                *series("attitude", "attitude vs reference"),
                *series("error", "tracking error in ±F(t)"),
                *series("torque", "commanded vs delivered torque"),
            ),
            rrb.Vertical(
                rrb.Spatial3DView(origin="/world", name="canopy and substage"),
                *series("disturbance", "true vs estimated disturbance"),
                rrb.TimeSeriesView(origin="/faults", name="fault timeline"),
                rrb.TimeSeriesView(origin="/links", name="link transit (us)"),
                rrb.TimeSeriesView(origin="/timing", name="step timing (us)"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def open_stream(
    mode: str, rrd_path: Path, recording_id: str, axes: Iterable[str] = ("yaw",)
) -> tuple[rr.RecordingStream | None, str]:
    """A Rerun recording stream with its sink(s), or ``None`` for ``off``; returns (stream, where)."""
    if mode == "off":
        return None, "off"
    import rerun as rr

    stream = rr.RecordingStream("parafoil-hil", recording_id=recording_id)
    bp = blueprint(tuple(axes))
    if mode == "auto":
        mode = "connect" if viewer_listening() else f"save={rrd_path}"
    if mode.startswith("connect"):
        url = mode.partition("=")[2] or DEFAULT_URL
        stream.set_sinks(rr.GrpcSink(url), default_blueprint=bp)
        where = f"live to {url}"
    elif mode == "serve-web":
        url = stream.serve_grpc(default_blueprint=bp)
        rr.serve_web_viewer(open_browser=False, connect_to=url)
        where = f"web viewer on http://127.0.0.1:9090 ({url})"
    elif mode.startswith("save"):
        path = Path(mode.partition("=")[2] or rrd_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        stream.set_sinks(rr.FileSink(str(path)), default_blueprint=bp)
        where = f"saved to {path}"
    else:
        raise ValueError(f"unknown --rerun mode {mode!r}: connect[=URL] | serve-web | save=PATH | off | auto")
    return stream, where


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
        # Live plots at scalar_hz (every n-th step, all series the same steps); the MCAP keeps
        # every step. Only the scenario's axes are plotted.
        self.every = max(1, int(round(1.0 / (scalar_hz * step_s))))
        self.axes = [(AXES.index(a), a) for a in axes]
        self.offsets = offsets
        self.pose_every = max(1, int(round(1.0 / (pose_hz * step_s))))
        self.columns: dict[str, list[tuple[float, ...]]] = defaultdict(list)  # (sim_s, wall_ns, *values)
        self.rows: dict[int, dict] = {}
        self.logged_scalars = 0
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

    GROUPS = {
        # entity suffix -> series names; one Scalars row of all of them per plotted step
        "attitude": ("measured", "reference"),
        "error": ("e", "+F", "-F"),
        "torque": ("commanded", "delivered"),
        "disturbance": ("true", "estimate"),
        "faults/eta": ("eta",),
        "faults/bias": ("bias",),
    }

    def _declare(self) -> None:
        rr = self.rr
        for _, axis in self.axes:
            for group, names in self.GROUPS.items():
                root, _, leaf = group.partition("/")
                entity = f"/{root}/{axis}" + (f"/{leaf}" if leaf else "")
                rr.log(entity, rr.SeriesLines(names=list(names)), static=True, recording=self.stream)
        rr.log("/timing", rr.SeriesLines(names=["lateness", "execution", "loop latency"]), static=True,
               recording=self.stream)  # fmt: skip
        rr.log("/links", rr.SeriesLines(names=["state", "command", "delivered"]), static=True,
               recording=self.stream)  # fmt: skip

    def _add(self, entity: str, sim_s: float, wall_ns: int, values: Iterable[float]) -> None:
        self.columns[entity].append((sim_s, wall_ns, *values))

    def message(self, kind: MessageType, step: int, values: np.ndarray, log_ns: int, send_ns: int) -> None:
        """One decoded wire message (values in the rows of ``FIELDS[kind]``)."""
        if step % self.every:
            return
        t = step * self.h
        if kind == MessageType.TIMING:
            timing = [v if v >= 0 else np.nan for v in named(kind, values)["timing"]]
            self._add("/timing", t, log_ns, timing)
            return
        row = self.rows.setdefault(step, {})
        row[kind] = (values, (log_ns - send_ns) / 1e3)
        if kind == MessageType.STATE and step % (self.pose_every * self.every) < self.every and self.stream:
            self._pose(t, log_ns, values)
        if len(row) < 3:
            if len(self.rows) > 2000:  # rows that will never complete (a lost datagram)
                for old in sorted(self.rows)[:1000]:
                    del self.rows[old]
            return
        del self.rows[step]
        (state, t_state), (command, t_command), (delivered, t_delivered) = (
            (named(kind, row[kind][0]), row[kind][1])
            for kind in (MessageType.STATE, MessageType.COMMAND, MessageType.DELIVERED)
        )
        attitude, reference, bound = state["attitude"], command["reference"], command["bound"]
        # the true disturbance: the fault torque plus the noise (tau_c - tau + tau_d)
        true = delivered["delivered"] - command["torque"] + state["disturbance"]
        for i, axis in self.axes:
            funnel = bound[i] if bound[i] >= 0 else np.nan  # -1: the law has no bound
            error = attitude[i] - reference[i]
            self._add(f"/attitude/{axis}", t, log_ns, (attitude[i], reference[i]))
            self._add(f"/error/{axis}", t, log_ns, (error, funnel, -funnel))
            self._add(f"/torque/{axis}", t, log_ns, (command["torque"][i], delivered["delivered"][i]))
            self._add(f"/disturbance/{axis}", t, log_ns, (true[i], command["disturbance_estimate"][i]))
            self._add(f"/faults/{axis}/eta", t, log_ns, (delivered["efficiency"][i],))
            self._add(f"/faults/{axis}/bias", t, log_ns, (delivered["bias"][i],))
        self._add("/links", t, log_ns, (t_state, t_command, t_delivered))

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
