"""Config files: every kind of mistake gets an error naming the file, the field and the reason."""

import subprocess
import sys

import pytest

from hil.config.loading import ConfigError
from hil.config.parameters import load_parameter_set
from hil.config.scenario import available_scenarios, load_scenario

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


def write(tmp_path, text, name="bad.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_every_shipped_scenario_and_parameter_set_loads():
    assert len(available_scenarios()) >= 7
    for name in available_scenarios():
        load_scenario(name)
    for name in ("heavy", "scaled"):
        load_parameter_set(name)


def test_good_file_loads(tmp_path):
    assert load_scenario(write(tmp_path, GOOD)).scenario.duration_s == 1.0


@pytest.mark.parametrize(
    "edit, field, reason",
    [
        (lambda s: s.replace("duration_s = 1.0\n", ""), "scenario.duration_s", "missing"),
        (
            lambda s: s.replace("duration_s = 1.0", 'duration_s = "long"'),
            "scenario.duration_s",
            "valid number",
        ),
        (
            lambda s: s.replace("duration_s = 1.0", "duration_s = -1.0"),
            "scenario.duration_s",
            "greater than 0",
        ),
        (
            lambda s: s.replace("duration_s = 1.0", "duration_s = 1.0\ndurration = 2"),
            "scenario.durration",
            "unknown key",
        ),
        (lambda s: s + "\n[gains.fpbsmc]\nalpha2 = 1.0\n", "gains.fpbsmc", "(52)"),
        (
            lambda s: s + "\n[[faults]]\nstart_s = 0.0\nefficiency = 1.5\n",
            "faults.0.efficiency",
            "less than or equal",
        ),
        (lambda s: s.replace('kind = "sinusoid"', 'kind = "square"'), "reference", "kind"),
        (lambda s: s.replace("[reference]", "[reference"), "<syntax>", "not valid TOML"),
        (lambda s: s + '\n[plant]\nparameter_set = "nonexistent"\n', "plant.parameter_set", "file not found"),
        (lambda s: s + "\n[plant]\ninertia_kg_m2 = [1.0, 0.0, 1.0]\n", "plant.inertia_kg_m2.1", "than 0"),
    ],
)
def test_bad_files_get_clear_errors(tmp_path, edit, field, reason):
    path = write(tmp_path, edit(GOOD))
    with pytest.raises(ConfigError) as excinfo:
        load_scenario(path)
    message = str(excinfo.value)
    assert str(path) in message
    assert f"'{field}" in message
    assert reason in message


def test_extends_is_resolved_and_cycles_are_errors(tmp_path):
    write(tmp_path, GOOD, "base.toml")
    child = write(tmp_path, 'extends = "base.toml"\n[scenario]\nduration_s = 3.0\n', "child.toml")
    assert load_scenario(child).scenario.duration_s == 3.0
    write(tmp_path, 'extends = "b.toml"\n', "a.toml")
    write(tmp_path, 'extends = "a.toml"\n', "b.toml")
    with pytest.raises(ConfigError, match="circular"):
        load_scenario(tmp_path / "a.toml")


@pytest.mark.cli
def test_cli_reports_config_errors_without_a_traceback(tmp_path):
    path = write(tmp_path, GOOD.replace("duration_s = 1.0", "duration_s = -2.0"))
    out = subprocess.run(
        [sys.executable, "-m", "hil.cli", "sim", str(path)], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 2
    assert out.stderr.startswith(f"hil sim: {path}: ") and "scenario.duration_s" in out.stderr
    assert "Traceback" not in out.stderr
