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


class _Captured(Exception):
    def __init__(self, parser) -> None:
        self.parser = parser


def _every_parser():
    """``(command, parser)`` for ``hil``, each subcommand (nested ones too) and each process that
    ``hil`` hands its arguments to, whose parser is caught as it is about to parse."""
    import argparse

    from hil.cli import build_parser

    def walk(name, parser):
        yield name, parser
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub, child in action.choices.items():
                    if sub not in PASS_THROUGH:
                        yield from walk(f"{name} {sub}", child)

    yield from walk("hil", build_parser())
    import importlib

    original = argparse.ArgumentParser.parse_args

    def catch(self, *args, **kwargs):
        raise _Captured(self)

    argparse.ArgumentParser.parse_args = catch
    try:
        for name, (module, _) in sorted(PASS_THROUGH.items()):
            try:
                importlib.import_module(module).main([])
            except _Captured as caught:
                yield f"hil {name}", caught.parser
    finally:
        argparse.ArgumentParser.parse_args = original


HIDDEN = {("hil host-check", "--probe")}  # internal: the check starts one process per probe


def test_every_option_of_every_command_has_help_and_shows_its_default():
    import argparse

    seen, missing, no_default = set(), [], []
    for name, parser in _every_parser():
        seen.add(name)
        formatter = parser._get_formatter()
        for action in parser._actions:
            if isinstance(
                action, argparse._HelpAction | argparse._VersionAction | argparse._SubParsersAction
            ):
                continue
            flag = (action.option_strings or [action.dest])[0]
            if action.help is argparse.SUPPRESS:
                assert (name, flag) in HIDDEN, f"{name} {flag} is hidden from --help"
                continue
            if not action.help:
                missing.append(f"{name} {flag}")
                continue
            default = action.default
            meaningful = (
                default is not None and not isinstance(default, bool) and default not in ([], {}, (), "")
            )
            shown = (
                formatter._expand_help(action) if "%" in formatter._get_help_string(action) else action.help
            )
            if (
                meaningful
                and "default" not in formatter._get_help_string(action).lower()
                and "default" not in shown
            ):
                no_default.append(f"{name} {flag} (default {default!r})")
    assert {"hil run", "hil sim", "hil model check", "hil plant", "hil netem", "hil host-check"} <= seen
    assert not missing, f"options without help: {missing}"
    assert not no_default, f"options whose help does not show the default: {no_default}"


def test_hil_version_is_the_package_version(capsys):
    from importlib.metadata import version

    from hil.cli import main

    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"hil {version('parafoil-hil')}"


def test_hil_latency_study_draws_its_progress_from_the_batch(tmp_path, monkeypatch, capsys):
    """The bar follows the ``progress(done, steps)`` calls of the study's batch (on stderr, as `hil
    campaign`'s); the sweep itself is replaced here (its kernels compile for a minute)."""
    import hil.studies.latency
    from hil.cli import main

    calls = []

    def sweep(*args, progress=None, **kwargs):
        calls.append(args)
        for done in (250, 500, 1000):
            progress(done, 1000)
        return {}

    monkeypatch.setattr(hil.studies.latency, "study", sweep)
    assert main(["latency-study", "--out", str(tmp_path / "l"), "--duration", "1"]) == 0
    err = capsys.readouterr().err
    assert len(calls) == 1 and "latency-study: 100%" in err and "1000/1000" in err, err
    assert main(["latency-study", "--out", str(tmp_path / "l"), "--no-progress"]) == 0
    assert "latency-study:" not in capsys.readouterr().err


@pytest.mark.slow
def test_hil_latency_study_shows_its_progress(tmp_path):
    """A short sweep as a subprocess: the progress bar reaches every step of the batch, and the
    report is written."""
    done = _hil("latency-study", "--delays", "0", "5", "--controllers", "fpbsmc", "--duration", "0.5",
                "--out", str(tmp_path / "l"), timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "latency-study: 100%" in done.stderr and "500/500" in done.stderr, done.stderr
    assert (tmp_path / "l" / "report.md").exists()
