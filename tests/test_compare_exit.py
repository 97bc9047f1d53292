"""`hil compare` exits as `hil sim` does: 3 when a compared law's run diverged, with its report
still written; 0 when every run of both laws stayed finite."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil import cli
from hil.realtime.health import EXIT_LOOP_FAILED

LAWS = Path(__file__).with_name("user_laws.py")


@pytest.mark.parametrize(("law", "code"), [("HugeTorque", EXIT_LOOP_FAILED), ("PaperFpbsmc", 0)])
def test_compare_exits_3_for_a_diverged_law_and_still_writes_the_report(
    tmp_path, monkeypatch, capsys, law, code
):
    """A law of 1e300 N m diverges on its first step: `hil compare` writes compare.md and
    compare.json, names each lost run on stderr and exits 3. The paper's FPBSMC through the same
    plug-in path loses no run and exits 0."""
    monkeypatch.setattr("hil.studies.compare.SCENARIOS", ("iv_b1_no_faults",))  # one scenario, quick
    out = tmp_path / "cmp"
    name = f"{LAWS}:{law}"
    assert cli.main(["compare", "--controller", name, "--out", str(out), "--quick", "--jobs", "1"]) == code
    err = capsys.readouterr().err
    summary = json.loads((out / "compare.json").read_text())
    report = (out / "compare.md").read_text()
    assert "## Claims" in report
    if code:
        assert {(r["controller"], r["smdo"]) for r in summary["lost_runs"]} == {(name, True), (name, False)}
        assert all(r["diverged_at_s"] is not None and r["diverged_at_s"] < 0.01 for r in summary["lost_runs"])
        assert err.count("diverged at") == 2 and "Lost run" in report
    else:
        assert summary["lost_runs"] == [] and "diverged" not in err and "Lost run" not in report


def test_compare_writes_its_report_when_a_law_fails_mid_run(tmp_path, monkeypatch, capsys):
    """A law that returns NaN from 0.5 s stops its runs with a law failure (command_nonfinite): the
    comparison used to end there with no report. Now those runs are lost (their failure named),
    the other runs go on, the report is written and `hil compare` exits 3."""
    monkeypatch.setattr("hil.studies.compare.SCENARIOS", ("iv_b1_no_faults",))
    out = tmp_path / "cmp"
    name = f"{LAWS}:NanLaw"
    assert cli.main(["compare", "--controller", name, "--out", str(out), "--quick", "--jobs", "1"]) == 3
    err = capsys.readouterr().err
    summary = json.loads((out / "compare.json").read_text())
    lost = summary["lost_runs"]
    assert {(r["controller"], r["smdo"]) for r in lost} == {(name, True), (name, False)}
    assert all(r["law_failure"]["kind"] == "command_nonfinite" for r in lost)
    assert err.count("failed (command_nonfinite)") == 2
    assert "Lost run" in (out / "compare.md").read_text()
    assert {r["controller"] for r in summary["runs"]} >= {"fpbsmc", "bsmc", "pbc", name}
