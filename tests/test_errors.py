"""Bad input: every broken configuration or command line gets one line and exit 2, before anything starts.

Each case of the table runs the real ``hil`` command line (``hil.cli.main``, in this process; a
few also as a subprocess, below) and checks the rule of docs/integrity.md: exit 2, exactly one
line on stderr, that line names the file or option and the reason, no traceback, no process
started (``subprocess.Popen`` is made to fail) and no run directory written. The cases marked
``listed`` are the broken inputs the loop-integrity review found; the others were found by trying
every subcommand's options with absurd values.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from hil.cli import main

GOOD = """
[scenario]
name = "t"
experiment = "test"
title = "t"
duration_s = 1.0

[reference]
kind = "sinusoid"
amplitude_rad = 0.2
frequency_rad_s = 1.0
"""

CAMPAIGN = """
[campaign]
name = "c"

[[sweep]]
name = "s"
scenario = ["iv_b1_no_faults"]
"""


def _free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _files(d: Path) -> dict[str, Path]:
    """The broken (and a few good) input files of the table, written in ``d``."""
    files = {}

    def put(name: str, text: str | bytes) -> Path:
        path = d / name
        path.write_bytes(text if isinstance(text, bytes) else text.encode())
        files[name] = path
        return path

    put("good.toml", GOOD)
    put("extends_dot.toml", 'extends = "."\n' + GOOD)
    put("extends_self.toml", 'extends = "extends_self.toml"\n' + GOOD)
    put("cycle_a.toml", 'extends = "cycle_b.toml"\n')
    put("cycle_b.toml", 'extends = "cycle_a.toml"\n')
    put("latin1.toml", GOOD.replace('title = "t"', 'title = "Fallschirm f\u00fcr Stufe"').encode("latin-1"))
    put("deep0.toml", GOOD)
    for i in range(1, 1500):
        put(f"deep{i}.toml", f'extends = "deep{i - 1}.toml"\n')
    put("missing_base.toml", 'extends = "no_such_base.toml"\n')
    put("duration_1e300.toml", GOOD.replace("duration_s = 1.0", "duration_s = 1e300"))
    put("tiny_step.toml", GOOD.replace("duration_s = 1.0", "duration_s = 100.0\nstep_s = 1e-9"))
    put("noise_inf.toml", GOOD + '[disturbance]\nkind = "white_noise"\nstd_Nm = inf\n')
    put("noise_negative.toml", GOOD + '[disturbance]\nkind = "white_noise"\nstd_Nm = -5.0\n')
    os.mkfifo(d / "fifo.toml")  # reading it would block for ever
    files["fifo.toml"] = d / "fifo.toml"
    put("noise_huge.toml", GOOD + '[disturbance]\nkind = "white_noise"\nstd_Nm = 1e300\n')
    put("attitude_huge.toml", GOOD + "[plant]\ninitial_attitude_rad = [1e300, 0.0, 0.0]\n")
    put("gain_nan.toml", GOOD + "[gains.smdo]\nalpha1 = nan\n")
    put("campaign_1e9_seeds.toml", CAMPAIGN + "seed = { first = 0, count = 1_000_000_000 }\n")
    put("campaign_grid.toml", CAMPAIGN + "fault_scale = [" + ", ".join(["1.0"] * 1000) + "]\nseed = "
        "{ first = 0, count = 1000 }\n")  # fmt: skip
    put("campaign_duration.toml", CAMPAIGN + "duration_s = 1e300\n")
    put("not.mcap", b"this is not an MCAP file\n")
    put("empty.key", b"")
    put("good.key", b"a passphrase\n")
    from mcap.writer import Writer

    with open(d / "good.mcap", "wb") as f:  # a real MCAP (with nothing in it), to get past the file check
        writer = Writer(f)
        writer.start()
        writer.finish()
    files["good.mcap"] = d / "good.mcap"
    (d / "a_file").write_text("x")
    put("actuator_brakes_limit.toml", GOOD + '[actuator]\nkind = "brakes"\ntorque_limit_Nm = 1e4\n')
    put("actuator_ideal_rate.toml", GOOD + "[actuator]\ntorque_rate_Nm_s = 1e4\n")
    put("actuator_limited_limit.toml", GOOD + '[actuator]\nkind = "limited"\ntorque_limit_Nm = 5e3\n')
    put("map_no_axis.toml", '[claim_map]\nname = "m"\ntitle = "m"\n')
    claim_map = '[claim_map]\nname = "m"\ntitle = "m"\n'
    for name, setting, values in CLAIM_MAP_AXES:
        put(name, claim_map + f'[[axis]]\nsetting = "{setting}"\nvalues = {values}\n')
    return files


# broken claim-map axes (hil claim-map): file, setting, values
CLAIM_MAP_AXES = [
    ("map_inertia_zero.toml", "inertia_scale", "[1.0, 0.0]"),
    ("map_inertia_negative.toml", "inertia_scale", "[-1.0]"),
    ("map_delay_negative.toml", "delay_steps", "[-1]"),
    ("map_delay_fraction.toml", "delay_steps", "[2.5]"),
    ("map_noise_negative.toml", "noise_std_Nm", "[-5.0]"),
    ("map_torque_zero.toml", "torque_limit_Nm", "[0.0]"),
    ("map_slew_alone.toml", "slew_time_s", "[1.0]"),
]


# (id, argv with {file} names from _files, {tmp} the test's directory, {closed} a port nothing listens on,
#  and the strings the one line must hold); "listed": a case of the loop-integrity review
CASES = [
    # scenario and campaign files
    ("listed: extends '.'", ["sim", "{extends_dot.toml}"], ["extends_dot.toml", "extends", "directory"]),
    ("extends itself", ["sim", "{extends_self.toml}"], ["extends_self.toml", "extends", "the file itself"]),
    ("listed: extends cycle", ["sim", "{cycle_a.toml}"], ["cycle_", "extends", "circular"]),
    ("listed: not UTF-8", ["sim", "{latin1.toml}"], ["latin1.toml", "not UTF-8"]),
    ("listed: extends 1,500 deep", ["sim", "{deep1499.toml}"], ["deep", "extends", "longer than 16"]),
    (
        "listed: missing extends target",
        ["sim", "{missing_base.toml}"],
        ["missing_base.toml", "extends", "no_such_base.toml", "file not found"],
    ),
    (
        "listed: duration_s 1e300",
        ["sim", "{duration_1e300.toml}"],
        ["duration_1e300.toml", "scenario.duration_s", "less than or equal to 3600"],
    ),
    (
        "step count",
        ["sim", "{tiny_step.toml}"],
        ["tiny_step.toml", "scenario.duration_s", "at most 3,600,000"],
    ),
    (
        "listed: noise std inf",
        ["sim", "{noise_inf.toml}"],
        ["noise_inf.toml", "disturbance.std_Nm", "finite"],
    ),
    (
        "listed: noise std negative",
        ["sim", "{noise_negative.toml}"],
        ["noise_negative.toml", "disturbance.std_Nm", "greater than or equal to 0"],
    ),
    ("a FIFO as the scenario", ["sim", "{fifo.toml}"], ["fifo.toml", "not a regular file"]),
    (
        "noise std 1e300",
        ["sim", "{noise_huge.toml}"],
        ["noise_huge.toml", "disturbance.std_Nm", "less than or equal to 100000000"],
    ),
    (
        "initial attitude 1e300",
        ["sim", "{attitude_huge.toml}"],
        ["attitude_huge.toml", "plant.initial_attitude_rad", "outside the plant's envelope"],
    ),
    ("a gain NaN", ["sim", "{gain_nan.toml}"], ["gain_nan.toml", "gains.smdo.alpha1", "finite"]),
    ("scenario not found", ["sim", "no_such_scenario"], ["no_such_scenario.toml", "file not found"]),
    (
        "listed: campaign 1e9 seeds",
        ["campaign", "{campaign_1e9_seeds.toml}", "--out", "{tmp}/c", "--dry-run"],
        ["campaign_1e9_seeds.toml", "'sweep'", "1,000,000,000 runs", "at most 100,000"],
    ),
    (
        "campaign grid",
        ["campaign", "{campaign_grid.toml}", "--out", "{tmp}/c", "--dry-run"],
        ["campaign_grid.toml", "1,000,000 runs"],
    ),
    (
        "campaign duration",
        ["campaign", "{campaign_duration.toml}", "--out", "{tmp}/c", "--dry-run"],
        ["campaign_duration.toml", "sweep.0.duration_s", "less than or equal to 3600"],
    ),
    # hil run
    (
        "listed: run --rerun bogus",
        ["run", "--rerun", "bogus", "--out", "{tmp}/run"],
        ["--rerun", "'bogus' is not a Rerun sink"],
    ),
    (
        "listed: run --duration -5",
        ["run", "--duration", "-5", "--out", "{tmp}/run"],
        ["--duration", "'-5'", "> 0"],
    ),
    (
        "run --duration below one step",
        ["run", "--duration", "0.0001", "--out", "{tmp}/run"],
        ["hil run: --duration: 0.0001 s is shorter than one step (0.001 s)"],
    ),
    ("run --duration 1e300", ["run", "--duration", "1e300", "--out", "{tmp}/run"], ["--duration", "<= 3600"]),
    ("listed: run --rate 0", ["run", "--rate", "0", "--out", "{tmp}/run"], ["--rate", "'0'", "> 0"]),
    ("listed: run --rate -1000", ["run", "--rate", "-1000", "--out", "{tmp}/run"], ["--rate", "> 0"]),
    ("listed: run --rate nan", ["run", "--rate", "nan", "--out", "{tmp}/run"], ["--rate", "'nan'"]),
    ("listed: run --rate inf", ["run", "--rate", "inf", "--out", "{tmp}/run"], ["--rate", "'inf'"]),
    ("run --rate x", ["run", "--rate", "x", "--out", "{tmp}/run"], ["--rate", "'x' is not a number"]),
    (
        "run steps at --rate",
        ["run", "--rate", "100000", "--duration", "3000", "--out", "{tmp}/run"],
        ["--rate", "300,000,000 steps"],
    ),
    (
        "listed: run --rerun connect, no viewer",
        ["run", "--rerun", "connect=rerun+http://127.0.0.1:{closed}/proxy", "--out", "{tmp}/run"],
        ["--rerun", "no Rerun viewer listens at 127.0.0.1:{closed}"],
    ),
    (
        "listed: run --key-file missing",
        ["run", "--key-file", "{tmp}/no.key", "--out", "{tmp}/run"],
        ["--key-file", "no.key", "No such file"],
    ),
    (
        "listed: run --key-file unreadable",
        ["run", "--key-file", "{tmp}", "--out", "{tmp}/run"],
        ["--key-file", "cannot read the key file"],
    ),
    (
        "run --key-file empty",
        ["run", "--key-file", "{empty.key}", "--out", "{tmp}/run"],
        ["--key-file", "empty"],
    ),
    ("run --watchdog-ms 0", ["run", "--watchdog-ms", "0", "--out", "{tmp}/run"], ["--watchdog-ms", "> 0"]),
    (
        "run --max-overruns 0",
        ["run", "--max-overruns", "0", "--out", "{tmp}/run"],
        ["--max-overruns", ">= 1"],
    ),
    (
        "run --time-scale nan",
        ["run", "--time-scale", "nan", "--out", "{tmp}/run"],
        ["--time-scale", "> 0"],
    ),
    (
        "run --time-scale 1e300",
        ["run", "--time-scale", "1e300", "--out", "{tmp}/run"],
        ["--time-scale", "<= 20", "lockstep"],
    ),
    (
        "run --device with a bad port",
        ["run", "--backend", "mavlink", "--device", "udpout:127.0.0.1:99999", "--out", "{tmp}/run"],
        ["--device", "port 1-65535"],
    ),
    (
        "run --device that is no link",
        ["run", "--backend", "mavlink", "--device", "bogus://x", "--out", "{tmp}/run"],
        ["--device", "not a MAVLink link"],
    ),
    (
        "vehicle check --rate 0",
        ["vehicle", "check", "--device", "udpout:127.0.0.1:14550", "--rate", "0"],
        ["--rate", "> 0"],
    ),
    (
        "run --foxglove with no port",
        ["run", "--foxglove", "nonsense", "--out", "{tmp}/run"],
        ["--foxglove", "nonsense"],
    ),
    (
        "run --law-budget-us -1",
        ["run", "--law-budget-us", "-1", "--out", "{tmp}/run"],
        ["--law-budget-us", "> 0"],
    ),
    (
        "run --netem without link",
        ["run", "--netem", "delay 5ms", "--out", "{tmp}/run"],
        ["--netem", "is not LINK=SPEC"],
    ),
    (
        "run --netem unknown link",
        ["run", "--netem", "sideways=delay 5ms", "--out", "{tmp}/run"],
        ["--netem", "unknown link 'sideways'"],
    ),
    ("run --netem bad spec", ["run", "--netem", "state=delay fast", "--out", "{tmp}/run"], ["--netem state"]),
    (
        "run --scenario missing",
        ["run", "--scenario", "no_such_scenario", "--out", "{tmp}/run"],
        ["no_such_scenario.toml", "file not found"],
    ),
    (
        "run --scenario broken",
        ["run", "--scenario", "{noise_inf.toml}", "--out", "{tmp}/run"],
        ["noise_inf.toml", "disturbance.std_Nm"],
    ),
    ("run --out is a file", ["run", "--out", "{tmp}/a_file"], ["--out", "a_file", "a file, not a directory"]),
    (
        "run --summary under a file",
        ["run", "--summary", "{tmp}/a_file/s.json", "--out", "{tmp}/run"],
        ["--summary", "a_file is a file"],
    ),
    ("run --controller xyz", ["run", "--controller", "xyz", "--out", "{tmp}/run"], ["--controller", "'xyz'"]),
    # replay and recover
    ("listed: replay missing file", ["replay", "{tmp}/no.mcap"], ["mcap", "no.mcap", "No such file"]),
    ("listed: replay non-MCAP", ["replay", "{not.mcap}"], ["mcap", "not.mcap", "not an MCAP file"]),
    ("listed: recover missing file", ["recover", "{tmp}/no.mcap"], ["mcap", "no.mcap", "No such file"]),
    ("listed: recover non-MCAP", ["recover", "{not.mcap}"], ["not.mcap", "not an MCAP file"]),
    (
        "recover onto itself",
        ["recover", "{good.mcap}", "--out", "{good.mcap}"],
        ["--out", "is the input file"],
    ),
    (
        "listed: replay --connect, no viewer",
        ["replay", "{good.mcap}", "--connect", "rerun+http://127.0.0.1:{closed}/proxy"],
        ["--connect", "no Rerun viewer listens"],
    ),
    ("listed: replay --speed -1", ["replay", "{good.mcap}", "--speed", "-1"], ["--speed", "'-1'", ">= 0"]),
    ("replay --rerun-hz 0", ["replay", "{good.mcap}", "--rerun-hz", "0"], ["--rerun-hz", "> 0"]),
    (
        "replay --save under a file",
        ["replay", "{good.mcap}", "--save", "{tmp}/a_file/x.rrd"],
        ["--save", "a_file"],
    ),
    # the other commands
    ("listed: sim --duration -1", ["sim", "{good.toml}", "--duration", "-1"], ["--duration", "'-1'"]),
    (
        "sim --duration below one step",
        ["sim", "{good.toml}", "--duration", "1e-5"],
        ["--duration", "shorter than one step"],
    ),
    ("sim --seed -1", ["sim", "{good.toml}", "--seed", "-1"], ["--seed", ">= 0"]),
    (
        "listed: latency-study --controllers xyz",
        ["latency-study", "--controllers", "xyz", "--out", "{tmp}/l"],
        ["--controllers", "unknown controller 'xyz'"],
    ),
    (
        "latency-study --delays -1",
        ["latency-study", "--delays", "-1", "--out", "{tmp}/l"],
        ["--delays", ">= 0"],
    ),
    (
        "latency-study --jitter-fraction nan",
        ["latency-study", "--jitter-fraction", "nan", "--out", "{tmp}/l"],
        ["--jitter-fraction"],
    ),
    (
        "latency-study --scenario broken",
        ["latency-study", "--scenario", "{noise_inf.toml}", "--out", "{tmp}/l"],
        ["noise_inf.toml", "finite"],
    ),
    ("listed: paper --jobs 0", ["paper", "--jobs", "0", "--out", "{tmp}/p"], ["--jobs", "'0'", ">= 1"]),
    (
        "listed: campaign --scheduler malformed",
        ["campaign", "iv_b2_comparison", "--out", "{tmp}/c", "--scheduler", "tcp:/x"],
        ["--scheduler", "'tcp:/x'", "Dask"],
    ),
    (
        "campaign --scheduler no port",
        ["campaign", "iv_b2_comparison", "--out", "{tmp}/c", "--scheduler", "tcp://host"],
        ["--scheduler", "tcp://HOST:PORT"],
    ),
    (
        "campaign --workers 0",
        ["campaign", "iv_b2_comparison", "--out", "{tmp}/c", "--workers", "0"],
        ["--workers"],
    ),
    (
        "campaign --batch-size -1",
        ["campaign", "iv_b2_comparison", "--out", "{tmp}/c", "--batch-size", "-1"],
        ["--batch-size"],
    ),
    ("model check --brakes 2", ["model", "check", "--brakes", "2"], ["--brakes", "<= 1"]),
    ("model check --panels -3", ["model", "check", "--panels", "-3"], ["--panels", ">= 0"]),
    (
        "model check --params missing",
        ["model", "check", "--params", "no_such_set"],
        ["no_such_set.toml", "not found"],
    ),
    ("model compare --duration nan", ["model", "compare", "--duration", "nan"], ["--duration", "'nan'"]),
    ("paper --out unwritable", ["paper", "--out", "/proc/hil-paper"], ["--out", "cannot write in /proc"]),
    # the processes alone
    (
        "plant --scenario missing",
        ["plant", "--scenario", "no_such_scenario"],
        ["--scenario", "no_such_scenario.toml", "file not found"],
    ),
    ("record --mcap unwritable", ["record", "--mcap", "/proc/hil.mcap"], ["--mcap", "cannot write in /proc"]),
    ("listed: plant --bind 99999", ["plant", "--bind", "99999"], ["--bind", "'99999' is not HOST:PORT"]),
    ("listed: plant --bind x", ["plant", "--bind", "127.0.0.1:x"], ["--bind", "is not HOST:PORT"]),
    ("plant --bind port 70000", ["plant", "--bind", "127.0.0.1:70000"], ["--bind", "to 65535"]),
    ("plant --notify bad", ["plant", "--notify", "nowhere"], ["--notify", "'nowhere' is not HOST:PORT"]),
    ("controller --peer-timeout-ms nan", ["controller", "--peer-timeout-ms", "nan"], ["--peer-timeout-ms"]),
    ("bridge --torque-limit-Nm -1", ["bridge", "--torque-limit-Nm", "-1"], ["--torque-limit-Nm", "> 0"]),
    (
        "bridge --signing-key missing",
        ["bridge", "--signing-key", "{tmp}/no.key"],
        ["--signing-key", "no.key"],
    ),
    ("record --chunk-kb 0", ["record", "--chunk-kb", "0"], ["--chunk-kb", ">= 1"]),
    ("record --rerun bogus", ["record", "--rerun", "nonsense"], ["--rerun", "not a Rerun sink"]),
    ("record --nice -5", ["record", "--nice", "-5"], ["--nice", ">= 0"]),
    (
        "netem --forward bad",
        ["netem", "--listen", "127.0.0.1:0", "--forward", "nowhere"],
        ["--forward", "'nowhere' is not HOST:PORT"],
    ),
    (
        "netem --seed -1",
        ["netem", "--listen", "127.0.0.1:0", "--forward", "127.0.0.1:9", "--seed", "-1"],
        ["--seed"],
    ),
    (
        "netem --release repeated",
        ["netem", "--listen", "127.0.0.1:0", "--forward", "127.0.0.1:9", "--release", "select,busy,spin=50"],
        ["--release", "'spin=50' after 'busy'", "give it once"],
    ),
    (
        "netem --release empty item",
        ["netem", "--listen", "127.0.0.1:0", "--forward", "127.0.0.1:9", "--release", "timerfd,,"],
        ["--release", "an empty item"],
    ),
    (
        "netem --release spin=abc",
        ["netem", "--listen", "127.0.0.1:0", "--forward", "127.0.0.1:9", "--release", "timerfd,spin=abc"],
        ["--release", "'abc' is not a number"],
    ),
    # [actuator] fields the kind does not use
    (
        "actuator torque_limit_Nm with brakes",
        ["sim", "{actuator_brakes_limit.toml}"],
        [
            "actuator_brakes_limit.toml",
            "actuator.torque_limit_Nm",
            "applies only to kind = 'limited'",
            "'brakes'",
        ],
    ),
    (
        "actuator torque_rate_Nm_s with ideal",
        ["sim", "{actuator_ideal_rate.toml}"],
        [
            "actuator_ideal_rate.toml",
            "actuator.torque_rate_Nm_s",
            "applies only to kind = 'limited'",
            "'ideal'",
        ],
    ),
    (
        "run --actuation brakes over a limited scenario's limit",
        ["run", "--scenario", "{actuator_limited_limit.toml}", "--actuation", "brakes", "--out", "{tmp}/run"],
        ["--actuation", "torque_limit_Nm", "'brakes' does not use"],
    ),
    # claim-map axes
    (
        "claim-map without an axis",
        ["claim-map", "{map_no_axis.toml}", "--out", "{tmp}/m"],
        ["map_no_axis.toml", "axis", "at least one [[axis]]"],
    ),
    (
        "claim-map inertia_scale 0",
        ["claim-map", "{map_inertia_zero.toml}", "--out", "{tmp}/m"],
        ["map_inertia_zero.toml", "axis.0.values.1", "inertia_scale must be > 0 (got 0)"],
    ),
    (
        "claim-map inertia_scale -1",
        ["claim-map", "{map_inertia_negative.toml}", "--out", "{tmp}/m"],
        ["map_inertia_negative.toml", "axis.0.values.0", "inertia_scale must be > 0 (got -1)"],
    ),
    (
        "claim-map delay_steps -1",
        ["claim-map", "{map_delay_negative.toml}", "--out", "{tmp}/m"],
        ["map_delay_negative.toml", "axis.0.values.0", "whole number of steps", "got -1"],
    ),
    (
        "claim-map delay_steps 2.5",
        ["claim-map", "{map_delay_fraction.toml}", "--out", "{tmp}/m"],
        ["map_delay_fraction.toml", "axis.0.values.0", "whole number of steps", "got 2.5"],
    ),
    (
        "claim-map noise_std_Nm -5",
        ["claim-map", "{map_noise_negative.toml}", "--out", "{tmp}/m"],
        ["map_noise_negative.toml", "axis.0.values.0", "noise_std_Nm must be >= 0"],
    ),
    (
        "claim-map torque_limit_Nm 0",
        ["claim-map", "{map_torque_zero.toml}", "--out", "{tmp}/m"],
        ["map_torque_zero.toml", "axis.0.values.0", "torque_limit_Nm must be > 0"],
    ),
    (
        "claim-map slew_time_s without a torque axis",
        ["claim-map", "{map_slew_alone.toml}", "--out", "{tmp}/m"],
        ["map_slew_alone.toml", "axis.0.setting", "needs a torque_limit_Nm axis before it"],
    ),
]


def _fill(text: str, files: dict[str, Path], tmp: Path, closed: int) -> str:
    text = text.replace("{tmp}", str(tmp)).replace("{closed}", str(closed))
    for name, path in files.items():
        text = text.replace("{" + name + "}", str(path))
    return text


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> tuple[Path, dict[str, Path]]:
    d = tmp_path_factory.mktemp("inputs")
    return d, _files(d)


@pytest.fixture
def no_processes(monkeypatch):
    """``subprocess.Popen`` fails the test: no case may start a process."""
    started: list = []

    def refuse(*args, **kwargs):
        started.append(args)
        raise AssertionError(f"a process was started: {args}")

    monkeypatch.setattr(subprocess, "Popen", refuse)
    return started


def _one_line(err: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}:\n{err}"
    assert "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize(("argv", "expected"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_each_broken_input_is_one_line_and_exit_2(argv, expected, inputs, no_processes, capsys, monkeypatch):
    d, files = inputs
    work = d / "cwd"
    work.mkdir(exist_ok=True)
    monkeypatch.chdir(work)  # a default run directory (logs/...) would land here
    closed = _free_port()
    code = main([_fill(a, files, d, closed) for a in argv])
    captured = capsys.readouterr()
    line = _one_line(captured.err)
    assert code == 2, line
    assert line.startswith("hil"), line
    for text in expected:
        assert _fill(text, files, d, closed) in line, line
    assert not no_processes
    assert not (d / "run").exists() and not list(work.iterdir()), "something was written before the error"
    assert not (d / "l").exists() and not (d / "p").exists(), "an output directory was written"


def test_a_port_in_use_is_named_before_the_process_starts(no_processes, capsys):
    """``hil plant`` alone on a UDP port another socket holds: the option, the port, the reason."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as holder:
        holder.bind(("127.0.0.1", 0))
        port = holder.getsockname()[1]
        for command in ("plant", "controller", "bridge", "record"):
            code = main([command, "--bind", f"127.0.0.1:{port}"])
            line = _one_line(capsys.readouterr().err)
            assert code == 2
            assert f"hil {command}: --bind: 127.0.0.1:{port}: cannot bind UDP port {port}: in use" in line


def test_the_maximums_are_the_documented_ones():
    """docs/integrity.md gives each maximum; the code has each once (hil/config/limits.py)."""
    from hil.config import limits

    doc = (Path(__file__).parents[1] / "docs" / "integrity.md").read_text()
    section = doc.split("## Bad configuration and command lines", 1)[1]
    for name in (
        "MAX_DURATION_S",
        "MAX_STEPS",
        "MAX_RATE_HZ",
        "MAX_RUNS",
        "MAX_EXTENDS_DEPTH",
        "MAX_FILE_BYTES",
    ):
        value = getattr(limits, name)
        assert name in section, name
        assert f"{value:,.0f}" in section or f"{value:g}" in section, (name, value)


SUBPROCESS_CASES = [
    (["run", "--rerun", "bogus", "--out", "{tmp}/run"], "hil run: --rerun: 'bogus' is not a Rerun sink"),
    (["sim", "{latin1.toml}"], "latin1.toml: field '<file>': not UTF-8 text"),
    (["replay", "{not.mcap}"], "not an MCAP file"),
    (["plant", "--bind", "99999"], "hil plant: --bind: '99999' is not HOST:PORT"),
]


@pytest.mark.cli
@pytest.mark.parametrize(("argv", "expected"), SUBPROCESS_CASES, ids=[c[0][0] for c in SUBPROCESS_CASES])
def test_the_installed_command_gives_the_same_one_line(argv, expected, inputs, tmp_path):
    """The same rule through a real ``python -m hil.cli`` process: nothing but the line."""
    d, files = inputs
    done = subprocess.run(
        [sys.executable, "-m", "hil.cli", *(_fill(a, files, d, 0) for a in argv)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    line = _one_line(done.stderr)
    assert done.returncode == 2 and _fill(expected, files, d, 0) in line, line
    assert done.stdout == "" and not (d / "run").exists() and not list(tmp_path.iterdir())
