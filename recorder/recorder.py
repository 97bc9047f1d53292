"""The recorder: receives every process's telemetry over UDP and writes one MCAP per run, live to Rerun.

The bench processes send a copy of each datagram they send (and the plant a TIMING datagram per
step) to the recorder's port without blocking (``--recorder HOST:PORT``), many copies to one
datagram (a batch, :mod:`hil.io.copies`); a single datagram is taken too. The recorder splits each
batch into its datagrams, decodes each with the same checks as every other receiver and writes
them to the MCAP file (:class:`hil.io.mcap_log.McapLog`):

- protobuf encoding (schemas from :mod:`hil.io.telemetry`), with Foxglove poses;
- ``log_time`` is the receive time and ``publish_time`` the header's send time, both ns since the
  Unix epoch;
- zstd chunks of ``--chunk-kb`` (default 128 kB, about 0.1 s of a 1 kHz run): a crash loses at
  most the open chunk;
- metadata ``run`` (scenario, parameter set, controller, seed, git revision, package versions),
  and the scenario file as an attachment;
- events: the fault schedule at the start, the processes' events and link counters at the end.

The same messages go to Rerun through :class:`hil.io.viewer.RerunLogger`, and with ``--foxglove``
to a live Foxglove view (:class:`hil.io.foxglove_live.FoxgloveLive`). SIGINT, SIGTERM or a STOP
datagram finishes the file properly. A write error (full disk, unwritable directory) is
reported in ``recorder.json`` and the log; the recorder then stops writing but keeps draining
its socket, so no sender is ever blocked by it.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import sys
import time
from dataclasses import asdict
from pathlib import Path

from hil.config.scenario import cases, load_scenario
from hil.io.copies import BATCH_REJECTS, MalformedBatch, is_batch, split
from hil.io.foxglove_live import LAYOUT, FoxgloveLive
from hil.io.keys import read_key
from hil.io.mcap_log import DATA_KINDS, McapLog, body_offsets
from hil.io.protocol import HEADER_OFFSETS, ControlCode, MessageType
from hil.io.provenance import git_revision, package_versions
from hil.io.telemetry import (
    CLASSES,
    NAMES,
    PACKAGE,
    TOPICS,
    link_stats,
    pose_messages,
    to_proto,
)
from hil.io.viewer import RerunLogger, open_stream
from hil.realtime.node import Node, UsageError, configure_receiver, read_report, run_node
from hil.realtime.options import RECORDER, add_options
from hil.realtime.transport import Endpoint, parse_address

TYPE_OFFSET = HEADER_OFFSETS["type"]  # the header byte that says which link a datagram belongs to
ACCEPTED = frozenset(DATA_KINDS | {MessageType.CONTROL})  # what the recorder's port takes
SCHEMA_NAMES = {kind: f"{PACKAGE}.{NAMES[kind]}" for kind in DATA_KINDS}  # each layout's MCAP schema
# The recorder's socket buffer: what it holds while the recorder is not scheduled. Linux gives
# twice what is asked, up to twice net.core.rmem_max (4 MB here: 8 MB, about 1,000 batches, 0.4 s
# of a 1 kHz lockstep loop at 10 x real time; the other endpoints keep 2 MB, doubled to 4)
RECEIVE_BUFFER = 1 << 22


class Recorder:
    def __init__(self, args: argparse.Namespace, node: Node) -> None:
        self.args, self.node = args, node
        if args.idle:  # before any thread exists: Rerun's threads inherit the policy
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        self.scenario = load_scenario(args.scenario)
        if args.duration:
            self.scenario = self.scenario.with_duration(args.duration)
        self.h = 1.0 / args.rate if args.rate else self.scenario.scenario.step_s
        self.path = Path(args.mcap)
        try:  # an unwritable place is one line before anything starts, not a traceback
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.log = McapLog(self.path, args.chunk_kb * 1024)
        except OSError as exc:
            raise UsageError(f"--mcap {self.path}: cannot write there: {exc.strerror or exc}") from None
        self.endpoint = Endpoint(
            parse_address(args.bind),
            "recorder",
            warn=node.log.warning,
            key=read_key(args.key_file) if args.key_file else None,
            rate_limit_pps=1e6,
        )
        self.endpoint.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER)
        configure_receiver(self.endpoint, args)
        self.stats = {kind: self.endpoint.link(NAMES[kind].lower()) for kind in DATA_KINDS}
        self.other = self.endpoint.link("other")
        # batches split, the datagrams they held, and those a stranger's rate limit left unread
        self.batches = {"received": 0, "datagrams": 0, "rate_limited": 0}
        self.batches_rejected = dict.fromkeys(BATCH_REJECTS, 0)  # dropped whole, by reason
        self.stop = False
        self.offsets = body_offsets(self.scenario)
        rrd = Path(args.rrd) if args.rrd else self.path.with_suffix(".rrd")
        stream, self.rerun_where, self.web = open_stream(
            args.rerun, rrd, recording_id=self.path.stem, axes=tuple(self.scenario.scenario.axes)
        )
        self.viewer = RerunLogger(
            stream,
            self.h,
            self.offsets,
            pose_hz=args.pose_hz,
            scalar_hz=args.rerun_hz,
            axes=tuple(self.scenario.scenario.axes),
        )
        self.pose_every = max(1, int(round(1.0 / (args.pose_hz * self.h))))
        self.live = FoxgloveLive.at(args.foxglove) if args.foxglove else None

    def write(
        self, topic: str, schema: str, message, log_time: int, publish_time: int, sequence: int = 0
    ) -> None:
        """One message to the MCAP, and to the live Foxglove view if there is one."""
        self.log.write(topic, schema, message, log_time, publish_time, sequence)
        if self.live is not None:
            self.live.write(topic, schema, message, log_time)

    def header(self) -> None:
        s = self.scenario
        controller, observer = cases(s)[0]
        metadata = {
            "scenario": s.scenario.name,
            "experiment": s.scenario.experiment,
            "parameter_set": s.plant.parameter_set,
            "plant_model": s.plant.model,
            "controller": self.args.controller or controller,
            "smdo": str(observer if self.args.smdo is None else self.args.smdo == "on"),
            "seed": str(s.scenario.seed),
            "step_s": repr(self.h),
            "git_revision": git_revision(),
            "packages": json.dumps(package_versions()),
        }
        now = time.time_ns()
        self.log.guarded(self.log.writer.add_metadata, "run", metadata)
        if s.source_path and Path(s.source_path).exists():
            source = Path(s.source_path)
            self.log.guarded(
                self.log.writer.add_attachment, now, now, source.name, "application/toml", source.read_bytes()
            )
        for segment in s.faults:
            event = CLASSES["Event"](kind="fault_segment", process="scenario", sim_time_s=segment.start_s,
                                     detail_json=json.dumps(asdict(segment)))  # fmt: skip
            self.write("/events", f"{PACKAGE}.Event", event, now, now)
            self.viewer.event("fault_segment", "scenario", segment.start_s, asdict(segment), now)

    def handle(self, data: bytes, source) -> None:
        """One datagram from the socket: a batch is split and each of its datagrams recorded as
        if it had come alone; a batch whose framing does not hold is counted and dropped whole."""
        if not is_batch(data):
            self.record(data, source)
            return
        try:
            datagrams = split(data)
        except MalformedBatch as exc:
            self.batches_rejected[exc.reason] += 1
            return
        self.batches["received"] += 1
        self.batches["datagrams"] += len(datagrams)
        allow = self.endpoint.allow
        for i, datagram in enumerate(datagrams):
            # the read paid for the first; each further datagram costs a stranger a token, as it
            # would alone (a peer is never limited): a batch multiplies no flood
            if i and not allow(source):
                self.batches["rate_limited"] += len(datagrams) - i
                return
            self.record(datagram, source)

    def record(self, data: bytes, source) -> None:
        """One datagram: checked (LinkStats.accept), then written to the MCAP and to the viewers."""
        log_ns = time.time_ns()
        kind = data[TYPE_OFFSET] if len(data) > TYPE_OFFSET else 0
        stats = self.stats.get(kind, self.other) if kind in DATA_KINDS else self.other
        message = stats.accept(data, ACCEPTED, source)
        if message is None:
            return
        stats.use(message)  # the recorder keeps every datagram it accepts
        if message.kind == MessageType.CONTROL:
            if message.code == ControlCode.STOP:
                self.stop = True
            return
        proto = to_proto(message.kind, message.seq, message.step, message.sim_time_ns, message.send_time_ns,
                         message.values)  # fmt: skip
        self.write(TOPICS[message.kind], SCHEMA_NAMES[message.kind], proto, log_ns,
                       message.send_time_ns, message.seq)  # fmt: skip
        if message.kind == MessageType.STATE and message.step % self.pose_every == 0:
            for topic, pose in pose_messages(log_ns, message.values, self.offsets):
                self.write(topic, "foxglove." + type(pose).__name__, pose, log_ns, message.send_time_ns)
        self.viewer.message(message.kind, message.step, message.values, log_ns, message.send_time_ns)

    def finish(self) -> None:
        self.endpoint.receive_all(self.handle)
        now = time.time_ns()
        run_dir = Path(self.args.run_dir) if self.args.run_dir else None
        if run_dir is not None:
            for name in ("plant", "controller", "bridge"):
                report = read_report(run_dir / f"{name}.json")
                if report is None:  # not written (a process killed, a full disk)
                    continue
                for e in report.get("events", []):
                    event = CLASSES["Event"](
                        kind=e["kind"],
                        process=name,
                        sim_time_s=e.get("sim_time_s", 0.0),
                        detail_json=json.dumps(e, default=float),
                    )
                    self.write("/events", f"{PACKAGE}.Event", event, e.get("wall_time_ns", now), now)
                    self.viewer.event(
                        e["kind"], name, e.get("sim_time_s", 0.0), e, e.get("wall_time_ns", now)
                    )
            for path in sorted(run_dir.glob("netem-*.json")):  # the applied impairment and its statistics
                netem = read_report(path)
                if netem is None:
                    continue
                event = CLASSES["Event"](
                    kind="netem", process=path.stem, sim_time_s=0.0, detail_json=json.dumps(netem)
                )
                self.write("/events", f"{PACKAGE}.Event", event, now, now)
            summary = read_report(run_dir / "summary.json") or {}
            if summary:
                for link, d in summary.get("links", {}).items():
                    self.write("/links", f"{PACKAGE}.LinkStats", link_stats(link, d), now, now)
        self.log.finish()
        self.viewer.close()
        if self.web is not None:  # `hil record --rerun serve-web` alone: served while it recorded
            self.web.stop()
        if self.live is not None:
            self.live.close()
        self.node.report.update(
            {
                "mcap": str(self.path),
                "rerun": self.rerun_where,
                "messages": self.log.counts,
                "received": {NAMES[k].lower(): s.received for k, s in self.stats.items()},
                "lost": {NAMES[k].lower(): s.lost for k, s in self.stats.items()},
                "rejected": {NAMES[k].lower(): sum(s.rejected.values()) for k, s in self.stats.items()}
                | {"other": sum(self.other.rejected.values())},
                "rejected_by_reason": self.rejected_by_reason(),
                "batches": self.batches | {"rejected": dict(self.batches_rejected)},
                "rate_limited": self.endpoint.rate_limited,
                "truncated": self.endpoint.truncated,
                "rerun_scalars": self.viewer.logged_scalars,
                "foxglove": self.live.url if self.live is not None else None,
                "foxglove_messages": dict(self.live.counts) if self.live is not None else None,
                "write_error": self.log.error,
            }
        )
        if self.log.error:
            self.node.log.error("%s", self.log.error)

    def rejected_by_reason(self) -> dict[str, dict[str, int]]:
        """Each link's rejections by reason (the reasons with none left out), and the others'."""
        links = [(NAMES[k].lower(), s) for k, s in self.stats.items()] + [("other", self.other)]
        return {name: {r: n for r, n in stats.rejected.items() if n} for name, stats in links}

    def main(self) -> int:
        def on_signal(signum, frame):
            self.stop = True

        if self.args.nice:
            os.nice(
                self.args.nice
            )  # the loop comes first; the socket buffer (RECEIVE_BUFFER) absorbs the lag
        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
        self.header()
        self.node.ready(self.endpoint.address)
        self.node.log.info("recording to %s; rerun %s", self.path, self.rerun_where)
        if self.live is not None:
            self.node.log.info("foxglove live view on %s (layout %s)", self.live.url, LAYOUT)
        last_flush = last_data = time.monotonic()
        limit = self.args.start_timeout_s  # before the first datagram the others may still start
        try:
            while not self.stop:
                if self.endpoint.wait_readable(0.02):
                    self.endpoint.receive_all(self.handle)
                    last_data, limit = time.monotonic(), self.args.exit_after_s
                elif time.monotonic() - last_data > limit:
                    self.node.log.warning("no telemetry for %.0f s: finishing the file", limit)
                    break
                if time.monotonic() - last_flush > self.args.flush_s:
                    self.viewer.flush()
                    last_flush = time.monotonic()
        finally:
            self.finish()
            self.endpoint.close()
        return 1 if self.log.error else 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_options(p, RECORDER)  # defined in hil.realtime.options, where `hil run` finds them too


def main(argv: list[str] | None = None) -> int:
    return run_node("recorder", "hil record", __doc__.splitlines()[0], add_arguments, Recorder, argv)


if __name__ == "__main__":
    sys.exit(main())
