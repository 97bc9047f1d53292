"""What the recorder's copies cost the loop: CPU per lockstep step of each process, recorder on
against off. Prints JSON.

With the recorder on, each process sends the recorder a copy of every datagram it sends, and the
plant a TIMING per step (:mod:`hil.io.copies`: the copies go out in batches). This runs the demo
(9-DOF, BLDC servos) in lockstep, ``--lockstep-schedule shared`` with blocking receives (the loop
on one CPU, the recorder on the other), with and without the recorder, interleaved. The CPU time
per step of a process is the difference of two runs' CPU time (1 s and ``1 + --seconds`` s
simulated) over the difference of their steps, so start-up cancels. Per tree it prints:

- ``cpu_us``: plant, controller, bridge (and the recorder) CPU us per step, recorder on and off,
  and ``copies_us``: on minus off, the copies' cost to each process;
- ``sim_per_wall``: the plant's steady state (from step 1000), recorder on and off;
- ``recorded``: each link's messages in the MCAP against its ``sent`` (every message recorded?),
  and the recorder's batches.

Then, on this tree alone:

- ``send``: the CPU us of one ``Endpoint.send`` of a STATE without a recorder, with each copy
  sent alone (the cost before batches), and batched; ``copy_us`` the copy's share;
- ``recorder``: a real recorder fed 8,000 and 40,000 datagrams a wall second (a 1 kHz lockstep
  loop at 2 x and 10 x real time) in batches: all recorded?, and its CPU us per datagram.

``--baseline DIR`` measures a second checkout too (for example one without batches), each round
interleaved with this one so the host's noise falls on both alike. The load average is printed
beside every figure: the machine may be shared.

    python bench/bench_copies.py                        # about 2 min
    python bench/bench_copies.py --baseline ../main --repeats 2
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PROCESSES = ("plant", "controller", "bridge", "recorder")


def load() -> float:
    return os.getloadavg()[0]


def one(record: bool, duration: float, out: Path) -> dict:
    """One lockstep run of the demo in this interpreter's tree: steps, CPU seconds, steady state."""
    from hil.bench.launcher import run_bench
    from hil.bench.options import BenchOptions

    options = BenchOptions(mode="lockstep", lockstep_schedule="shared", poll="block", duration=duration,
                           rerun="off", out=str(out), record=record)  # fmt: skip
    before = load()
    s = run_bench(options, log=lambda *_: None)
    reports = {}
    for name in PROCESSES:
        path = out / f"{name}.json"
        reports[name] = json.loads(path.read_text()) if path.exists() else {}
    row = {
        "steps": s.get("steps"),
        "cpu_s": {n: r.get("cpu_s") for n, r in reports.items() if r.get("cpu_s") is not None},
        "sim_per_wall": (reports["plant"].get("lockstep_steady") or {}).get("sim_per_wall"),
        "load": round((before + load()) / 2, 2),
    }
    if record:
        messages = s.get("recording", {}).get("messages", {})
        links = s.get("links", {})
        topics = {"state": "/plant/state", "command": "/controller/command", "delivered": "/bridge/delivered"}
        row["recorded"] = {
            link: {"sent": links.get(link, {}).get("sent"), "recorded": messages.get(t)}
            for link, t in topics.items()
        } | {"timing": {"steps": s.get("steps"), "recorded": messages.get("/plant/timing")}}
        row["batches"] = reports["recorder"].get("batches")
    return row


def run_in(tree: Path, record: bool, duration: float, out: Path) -> dict:
    """:func:`one` in a child interpreter whose ``hil`` (and processes) come from ``tree``."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    args = [sys.executable, __file__, "--one", "--record", "on" if record else "off",
            "--duration", str(duration), "--out", str(out)]  # fmt: skip
    done = subprocess.run(args, env=env, capture_output=True, text=True, timeout=600, cwd=tree)
    if done.returncode != 0:
        raise RuntimeError(f"{tree}: {done.stderr.strip().splitlines()[-1:] or done.returncode}")
    return json.loads(done.stdout)


def send_cost(rounds: int = 7, sends: int = 4000) -> dict:
    """CPU us of one ``Endpoint.send`` of a STATE (thread CPU clock), interleaved over ``rounds``:
    without a recorder, with each copy sent alone (a batch due at once: the cost before batches),
    and batched. A child process drains the recorder's socket, as the recorder does."""
    from hil.io.copies import BATCH_AGE_NS
    from hil.io.protocol import FIELDS, MessageType
    from hil.realtime.transport import Endpoint

    values = np.zeros((len(FIELDS[MessageType.STATE]), 3))
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    pid = os.fork()
    if pid == 0:  # the drain: read everything, stop at the empty datagram
        try:
            while sink.recv(1 << 16):
                pass
        finally:
            os._exit(0)
    endpoint = Endpoint(("127.0.0.1", 0), "bench")
    cases = {  # each a batch's age bound, or None: no recorder
        "no_recorder": None,
        "each_copy_alone": 0,  # due as soon as it holds one copy
        "batched": BATCH_AGE_NS,
    }
    times: dict[str, list[float]] = {name: [] for name in cases}
    try:
        for _ in range(rounds):
            for name, age_ns in cases.items():
                endpoint.copy_to = None if age_ns is None else sink.getsockname()
                endpoint.copies.max_age_ns = age_ns or 0
                start = time.thread_time()
                for k in range(sends):
                    endpoint.send("state", peer.getsockname(), MessageType.STATE, k, k, values=values)
                endpoint.flush()
                times[name].append((time.thread_time() - start) / sends * 1e6)
    finally:
        sink.sendto(b"", sink.getsockname())
        os.waitpid(pid, 0)
        endpoint.close(), sink.close(), peer.close()
    out = {name: round(float(np.median(t)), 2) for name, t in times.items()}
    return {
        "send_us": out,
        "copy_us": {
            "each_copy_alone": round(out["each_copy_alone"] - out["no_recorder"], 2),
            "batched": round(out["batched"] - out["no_recorder"], 2),
        },
        "load": round(load(), 2),
    }


def recorder_capacity(rate: float, seconds: float) -> dict:
    """A real recorder (``python -m recorder.recorder``, MCAP, no Rerun) fed ``rate`` datagrams per
    wall second for ``seconds``, in the lockstep mix (STATE, TIMING, COMMAND, DELIVERED per step)
    and in batches: how many it recorded, and its CPU us per datagram. A 1 kHz loop at 10 x real
    time sends 40,000 a second."""
    from hil.bench.options import free_ports
    from hil.io.copies import CopyBatch
    from hil.io.protocol import FIELDS, ControlCode, MessageType, encode

    steps = int(rate * seconds / 4)
    rng = np.random.default_rng(0)
    batches: list[tuple[int, bytes]] = []  # (the step after which it goes, batch)
    senders = {"plant": (MessageType.STATE, MessageType.TIMING), "controller": (MessageType.COMMAND,),
               "bridge": (MessageType.DELIVERED,)}  # fmt: skip
    for kinds in senders.values():
        step = [0]

        def send(data: bytes | bytearray, step: list[int] = step) -> None:
            batches.append((step[0], bytes(data)))

        batch = CopyBatch(send, max_age_ns=1 << 62)
        for k in range(steps):
            step[0] = k
            for kind in kinds:
                values = rng.normal(size=(len(FIELDS[kind]), 3))
                batch.add(encode(kind, k, k, k * 1_000_000, values=values), 0)
        batch.flush()
    batches.sort(key=lambda b: b[0])
    socks = {name: socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for name in ("sender", "control")}
    (port,) = free_ports(1)
    with tempfile.TemporaryDirectory() as tmp:
        command = [sys.executable, "-m", "recorder.recorder", "--bind", f"127.0.0.1:{port}", "--mcap",
                   f"{tmp}/r.mcap", "--rerun", "off", "--no-idle", "--nice", "0", "--out", tmp]  # fmt: skip
        recorder = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        try:
            assert recorder.stdout is not None and recorder.stdout.readline().startswith("READY")
            start = time.monotonic()
            step_s = seconds / steps
            for due, data in batches:
                wait = start + due * step_s - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                socks["sender"].sendto(data, ("127.0.0.1", port))
            sent_s = time.monotonic() - start
            time.sleep(0.5)
            socks["control"].sendto(
                encode(MessageType.CONTROL, 0, 0, 0, code=ControlCode.STOP), ("127.0.0.1", port)
            )
            recorder.wait(120)
        finally:
            if recorder.poll() is None:
                recorder.kill()
                recorder.wait()
            for sock in socks.values():
                sock.close()
        report = json.loads(Path(tmp, "recorder.json").read_text())
    datagrams = 4 * steps
    recorded = sum(v for t, v in report["messages"].items() if t.count("/") == 2 and not t.endswith("/pose"))
    return {
        "rate_per_s": rate,
        "sent_in_s": round(sent_s, 2),
        "datagrams": datagrams,
        "recorded": recorded,
        "all_recorded": recorded == datagrams,
        "recorder_cpu_s": round(report["cpu_s"], 2),  # start-up (about 1 s) included
        "load": round(load(), 2),
    }


def per_step(short: dict, long: dict) -> dict:
    steps = long["steps"] - short["steps"]
    return {
        n: round((long["cpu_s"][n] - short["cpu_s"][n]) / steps * 1e6, 1)
        for n in long["cpu_s"]
        if n in short["cpu_s"]
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="simulated seconds beyond the first")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--baseline", type=Path, help="a second checkout to measure, interleaved")
    parser.add_argument("--send-only", action="store_true", help="only the CPU cost of one send (seconds)")
    parser.add_argument("--capacity-only", action="store_true", help="only the recorder's capacity (seconds)")
    rates_help = "datagrams a second fed to a real recorder (1 kHz lockstep at 2 x and 10 x)"
    parser.add_argument("--recorder-rates", type=float, nargs="+", default=[8000.0, 40000.0], help=rates_help)
    parser.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--record", choices=("on", "off"), help=argparse.SUPPRESS)
    parser.add_argument("--duration", type=float, help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one(args.record == "on", args.duration, args.out)))
        return
    if args.send_only:
        print(json.dumps({"send": send_cost()}, indent=2))
        return
    if args.capacity_only:
        rows = [recorder_capacity(r, 2.0) for r in args.recorder_rates]
        a, b = rows[0], rows[-1]  # the CPU of one more datagram recorded: start-up cancels
        marginal = (b["recorder_cpu_s"] - a["recorder_cpu_s"]) / max(1, b["recorded"] - a["recorded"]) * 1e6
        print(json.dumps({"recorder": {"runs": rows, "cpu_us_per_datagram": round(marginal, 1)}}, indent=2))
        return
    trees = {"this": ROOT} | ({"baseline": args.baseline.resolve()} if args.baseline else {})
    rows: dict[str, list[dict]] = {name: [] for name in trees}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            for name, tree in trees.items():
                runs = {}
                for record in (True, False):
                    for duration in (1.0, 1.0 + args.seconds):
                        out = Path(tmp) / f"{name}-{r}-{record}-{duration}"
                        runs[record, duration] = run_in(tree, record, duration, out)
                on = per_step(runs[True, 1.0], runs[True, 1.0 + args.seconds])
                off = per_step(runs[False, 1.0], runs[False, 1.0 + args.seconds])
                long_on, long_off = runs[True, 1.0 + args.seconds], runs[False, 1.0 + args.seconds]
                rows[name].append(
                    {
                        "cpu_us": {"recorder_on": on, "recorder_off": off},
                        "copies_us": {n: round(on[n] - off[n], 1) for n in off if n in on},
                        "sim_per_wall": {"recorder_on": long_on["sim_per_wall"],
                                         "recorder_off": long_off["sim_per_wall"]},
                        "recorded": long_on.get("recorded"),
                        "batches": long_on.get("batches"),
                        "load": round(float(np.mean([run["load"] for run in runs.values()])), 2),
                    }
                )  # fmt: skip
    result = {
        "seconds": args.seconds,
        "repeats": args.repeats,
        "trees": {n: str(t) for n, t in trees.items()},
    }
    for name, runs_of_tree in rows.items():
        copies = {
            n: float(np.median([row["copies_us"][n] for row in runs_of_tree]))
            for n in runs_of_tree[0]["copies_us"]
        }
        result[name] = {"copies_us_median": copies, "runs": runs_of_tree}  # fmt: skip
    result["send"] = child(["--send-only"])["send"]  # this tree's
    result["recorder"] = child(["--capacity-only", "--recorder-rates", *map(str, args.recorder_rates)])[
        "recorder"
    ]
    print(json.dumps(result, indent=2))


def child(words: list[str]) -> dict:
    """This script's JSON, run again with ``words`` on this tree."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    done = subprocess.run([sys.executable, __file__, *words], env=env, capture_output=True, text=True,
                          timeout=600, check=True)  # fmt: skip
    return json.loads(done.stdout)


if __name__ == "__main__":
    main()
