"""The `hil` command hands a process's arguments to it whole, options first included.

argparse's REMAINDER does not take an option as its first word, so `hil plant --help` (the
README's own example) would be refused as "unrecognized arguments" if argparse parsed it.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from hil.cli import PASS_THROUGH

pytestmark = [pytest.mark.cli]  # every test runs `hil` as a subprocess


def _hil(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True, timeout=timeout
    )


@pytest.mark.parametrize("name", sorted(PASS_THROUGH))
def test_each_process_command_takes_its_own_options(name):
    done = _hil(name, "--help")
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith(f"usage: hil {name}")


@pytest.mark.bench
def test_a_process_alone_refuses_a_time_scale_its_watchdog_cannot_follow(tmp_path):
    out = tmp_path / "plant"
    done = _hil("plant", "--time-scale", "0.01", "--autostart", "--bind", "127.0.0.1:0",
                "--controller", "127.0.0.1:9", "--out", str(out))  # fmt: skip
    assert done.returncode == 1
    reason = "--watchdog-ms (100 ms) must span at least 5 steps: use a time scale of at least 0.05"
    assert reason in done.stderr
    assert reason in (out / "plant.log").read_text()  # the process's own log says why


@pytest.mark.parametrize(
    ("args", "reason"),
    [
        (["controller", "--time-scale", "0.02"], "--peer-timeout-ms (100 ms) must span at least 5 steps"),
        (["plant", "--time-scale", "2", "--mode", "lockstep"], "a time scale paces real time, not lockstep"),
        (["bridge", "--time-scale", "0.5", "--backend", "mavlink"], "servos over MAVLink move in wall time"),
    ],
)
@pytest.mark.bench
def test_each_process_checks_the_time_scale_itself(tmp_path, args, reason):
    done = _hil(*args, "--bind", "127.0.0.1:0", "--out", str(tmp_path / "p"))
    assert done.returncode == 1 and reason in done.stderr


def test_a_reader_that_leaves_early_gets_no_traceback():
    """`hil scenarios | head -1`: the pipe closes before the listing is written."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil.cli", "scenarios"], stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    proc.stdout.close()  # before the child has written anything (it is still importing)
    _, err = proc.communicate(timeout=60)
    assert b"Traceback" not in err and b"BrokenPipeError" not in err, err.decode()
    assert proc.returncode == 1


@pytest.mark.parametrize(("command", "process"), [("plant", "plant"), ("controller", "controller"),
                                                 ("bridge", "bridge"), ("record", "recorder")])  # fmt: skip
def test_each_process_shows_its_default_port(command, process):
    from hil.realtime.options import PORTS

    done = _hil(command, "--help")
    assert done.returncode == 0, done.stderr
    assert f"127.0.0.1:{PORTS[process]}" in done.stdout.replace("\n", " ")


def test_hil_run_reads_netem_links_and_refuses_a_spec_without_its_link():
    from hil.bench.options import BenchOptions
    from hil.cli import build_parser

    argv = ["run", "--netem", "state='delay 5ms'", "--netem", "command=loss 1%", "--netem", "state=delay 9ms"]
    options = BenchOptions.from_args(build_parser().parse_args(argv))
    assert options.netem == {"state": "delay 9ms", "command": "loss 1%"}  # the last spec of a link
    done = _hil("run", "--netem", "delay 5ms")
    assert done.returncode == 2 and "--netem: 'delay 5ms' is not LINK=SPEC" in done.stderr
