"""`hil compare`: a user's law beside a paper's law on the paper's experiments, on the same terms.

It runs IV-B1 (no faults), IV-B2 faults (a)-(d) and IV-B3 (chirp under fault (c)), each with and
without the SMDO, for the user's law and the law it is compared against (FPBSMC by default), and
BSMC and PBC with each scenario's own settings (the claims' rules compare with them). It writes

- ``DIR/compare.md``: the head-to-head metrics (the same as ``hil paper``'s runs, by
  :func:`hil.sim.metrics.compute_metrics`), and the paper's claims about FPBSMC with their rules
  (:func:`hil.studies.claims.evaluate_claims`) decided twice: for the law compared against, and for
  the user's law put in FPBSMC's place;
- ``DIR/compare.json``: every run's metrics, both sets of claims, the timings;
- ``DIR/NAME.png``: one figure per scenario like ``hil paper``'s (:func:`hil.studies.plots.scenario_figure`).

Scenarios run in parallel worker processes, as in ``hil paper``; a user's law runs in the scalar
simulator (:mod:`hil.sim.simulator`), the paper's laws in its compiled control stack.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

from hil.config.controllers import ControllerTable, anchored, resolve_controller
from hil.config.loading import ConfigError, read_toml, validate
from hil.config.scenario import Scenario, load_scenario
from hil.core.controllers.base import LawFailure
from hil.io.provenance import git_revision
from hil.sim.metrics import compute_metrics, failed_run_metrics
from hil.sim.simulator import SimulationResult, simulate
from hil.studies.claims import evaluate_claims
from hil.studies.paper import format_value

SCENARIOS = (
    "iv_b1_no_faults",
    "iv_b2_fault_a",
    "iv_b2_fault_b",
    "iv_b2_fault_c",
    "iv_b2_fault_d",
    "iv_b3_chirp",
)
BASELINES = ("bsmc", "pbc")  # the claims' rules compare FPBSMC with these
# The claims whose rule is about FPBSMC: decided for a law put in its place.
LAW_CLAIMS = (
    "IV-B1-all-track",
    "IV-B1-faster",
    "IV-B1-inside",
    "IV-B1-final",
    "IV-B2-peak",
    "IV-B2-faster",
    "IV-B2-final",
    "IV-B2-fpbsmc-no-smdo-d",
    "IV-B2-fpbsmc-smdo-inside",
    "IV-B2-smdo-accurate",
    "IV-B2-smdo-lowers",
    "IV-B3-inside",
    "IV-B3-estimate",
)
# (metric key, its heading, lower is better)
HEAD_TO_HEAD = (
    ("peak_error_after_onset_rad", "peak after onset (rad)"),
    ("rms_error_after_tf_rad", "RMS after Tf (rad)"),
    ("final_error_rad", "final (rad)"),
    ("settling_time_s", "settling (s)"),
    ("time_outside_bound_s", "outside F(t) (s)"),
    ("fault_estimate_relative_error", "D̂ err"),
)


def plan(scenario: Scenario, controller: str, against: str) -> list[tuple[str, bool]]:
    """The (law, SMDO) cases of one scenario: both laws with and without the SMDO, the baselines
    as the scenario has them."""
    wanted = [(law, o) for law in (controller, against) for o in (True, False)]
    wanted += [(b, o) for b in BASELINES for o in scenario.scenario.observer]
    return list(dict.fromkeys(wanted))  # in order, each once


def controller_table(path: str | Path, controller: str) -> ControllerTable:
    """The ``[controller]`` table of a TOML file (a scenario, or a file of that table alone): the
    law's parameters for ``hil compare --parameters``. It must name ``controller`` (its name or law)."""
    data = read_toml(Path(path))
    if "controller" not in data:
        raise ConfigError(path, "controller", "no [controller] table (law, name, parameters)")
    table = validate(path, data["controller"], ControllerTable)
    if controller not in (table.name, table.law):
        raise ConfigError(
            path, "controller", f"the table is for {table.label!r}, not for --controller {controller!r}"
        )
    table = replace(table, law=anchored(table.law, Path(path).parent))  # file.py:Class from its directory
    resolve_controller(controller, table, str(path))
    return table


def _prepare(
    name: str, quick: bool, duration: float | None = None, table: ControllerTable | None = None
) -> Scenario:
    scenario = load_scenario(name)
    if table is not None:
        scenario = replace(scenario, controller=table)
    if duration:
        return scenario.with_duration(duration)
    if quick and scenario.scenario.quick_duration_s is not None:
        scenario = scenario.with_duration(scenario.scenario.quick_duration_s)
    return scenario


def _run_scenario(
    name: str,
    quick: bool,
    controller: str,
    against: str,
    duration: float | None,
    table: ControllerTable | None,
):
    """Every case of one scenario (in a worker process): results, metrics, seconds. A case whose law
    failed (raised, or a non-finite torque: :class:`LawFailure`) has no result and the metrics of a
    lost run (:func:`failed_run_metrics`); the other cases go on."""
    scenario = _prepare(name, quick, duration, table)
    started = time.perf_counter()
    results: list[SimulationResult] = []
    metrics: list[dict] = []
    for c, o in plan(scenario, controller, against):
        try:
            result = simulate(scenario, c, o)
        except LawFailure as exc:
            metrics.append(failed_run_metrics(scenario, c, o, exc.kind, str(exc)))
            continue
        results.append(result)
        metrics.append(compute_metrics(scenario, result))
    return name, results, metrics, time.perf_counter() - started


def _in_fpbsmc_place(runs: list[dict], law: str) -> list[dict]:
    """The runs with ``law`` labelled ``fpbsmc`` (and the real FPBSMC's runs left out)."""
    return [dict(r, controller="fpbsmc") for r in runs if r["controller"] == law] + [
        r for r in runs if r["controller"] in BASELINES and r["controller"] != law
    ]


def law_claims(runs: list[dict], law: str) -> list[dict]:
    """The claims about FPBSMC decided for ``law`` in its place; their numbers name the law."""
    claims = [c for c in evaluate_claims(_in_fpbsmc_place(runs, law)) if c["id"] in LAW_CLAIMS]
    for c in claims:
        c["numbers"] = [{k.replace("fpbsmc", law): v for k, v in n.items()} for n in c["numbers"]]
        if "diverged_runs" in c:
            c["diverged_runs"] = [run.replace(" fpbsmc ", f" {law} ") for run in c["diverged_runs"]]
    return claims


def compare(
    controller: str,
    against: str = "fpbsmc",
    out: Path = Path("logs/compare"),
    quick: bool = False,
    jobs: int | None = None,
    log: Callable[[str], object] = print,
    scenarios: tuple[str, ...] | None = None,
    duration: float | None = None,
    parameters: str | Path | None = None,
) -> dict:
    """Run the comparison and write its report; return the summary (``compare.json``).

    ``parameters``: a TOML file whose ``[controller]`` table gives the law's parameters (default:
    its ``Parameters``' defaults). ``scenarios`` and ``duration`` narrow the comparison (tests);
    the report is the paper's with the defaults (:data:`SCENARIOS`).
    """
    scenarios = SCENARIOS if scenarios is None else scenarios
    from hil.studies.plots import scenario_figure

    table = None if parameters is None else controller_table(parameters, controller)
    for name, where in ((controller, "controller"), (against, "against")):
        resolve_controller(name, table, f"--{where}", where)  # before anything runs
    if controller == against:
        raise ConfigError("--against", "against", f"compare {controller} with another law, not itself")
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    runs: list[dict] = []
    figures: dict[str, str] = {}
    timing: dict[str, float] = {}
    jobs = jobs or min(len(scenarios), os.cpu_count() or 1)
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = [
            pool.submit(_run_scenario, n, quick, controller, against, duration, table) for n in scenarios
        ]
        for future in futures:
            name, results, metrics, seconds = future.result()
            timing[name] = seconds
            runs += metrics
            shown: list[SimulationResult] = [r for r in results if r.controller in (controller, against)]
            scenario = _prepare(name, quick, duration, table)
            figures[name] = scenario_figure(scenario, shown, out / f"{name}.png").name
            log(f"  {name}: {len(results)} runs in {seconds:.1f} s")
    claims = {law: law_claims(runs, law) for law in (against, controller)}
    summary = {
        "lost_runs": lost_runs(runs, (controller, against)),
        "controller": controller,
        "against": against,
        "quick": quick,
        "parameters": None if table is None else {"file": str(parameters), **table.parameters},
        "scenarios": list(scenarios),
        "git_revision": git_revision(),
        "wall_time_s": time.perf_counter() - started,
        "scenario_time_s": timing,
        "runs": runs,
        "claims": claims,
    }
    (out / "compare.json").write_text(json.dumps(summary, indent=2))
    (out / "compare.md").write_text(render(summary, figures))
    return summary


def lost_runs(runs: list[dict], laws: tuple[str, ...]) -> list[dict]:
    """The runs of the compared ``laws`` that diverged or went non-finite (``finite`` false): the
    comparison's loop failed for them (``hil compare`` exits 3, as ``hil sim`` does)."""
    return [
        {
            "scenario": r["scenario"],
            "controller": r["controller"],
            "smdo": r["smdo"],
            "diverged_at_s": r.get("diverged_at_s"),
            "law_failure": r.get("law_failure"),  # the law raised or went non-finite: no result
        }
        for r in runs
        if r["controller"] in laws and not r.get("finite", True)
    ]


def _better(mine: object, theirs: object) -> str:
    """Which of two values of a lower-is-better metric wins (``None``: not reached, the worst)."""
    if mine is None and theirs is None:
        return ""
    if mine == theirs:
        return "="
    if mine is None:
        return "✗"
    if theirs is None:
        return "✓"
    assert isinstance(mine, int | float) and isinstance(theirs, int | float), "metrics are numbers"
    return "✓" if mine < theirs else "✗"


def render(summary: dict, figures: dict[str, str]) -> str:
    law, against = summary["controller"], summary["against"]
    index = {(r["scenario"], r["controller"], r["smdo"]): r for r in summary["runs"]}
    mine = summary["claims"][law]
    theirs = {c["id"]: c for c in summary["claims"][against]}
    held = sum(1 for c in mine if c["reproduced"])
    lines = [
        f"# `{law}` against `{against}` on the paper's experiments",
        "",
        f"Generated by `hil compare --controller {law} --against {against}"
        f"{' --quick' if summary['quick'] else ''}` at git revision `{summary['git_revision']}` "
        f"in {summary['wall_time_s']:.0f} s. Scenarios: "
        + ", ".join(summary["scenarios"])
        + "; each law with and without the SMDO. Errors on the controlled axis (yaw), in rad."
        + (
            f" `{law}`'s parameters: {summary['parameters']}."
            if summary.get("parameters")
            else f" `{law}` runs with its default parameters."
        ),
        "",
        f"**The paper's claims about FPBSMC, with `{law}` in its place: {held} of {len(mine)} hold.** "
        f"Each rule is the one `hil paper` applies (docs/controllers.md), read with the law in FPBSMC's "
        f"place and BSMC and PBC as the baselines.",
        "",
    ]
    for r in summary.get("lost_runs", []):
        at = r["diverged_at_s"]
        lines.append(
            f"**Lost run:** `{r['controller']}` on {r['scenario']} "
            f"{'with' if r['smdo'] else 'without'} the SMDO "
            + (
                f"failed ({r['law_failure']['kind']}: {r['law_failure']['message']})"
                if r.get("law_failure")
                else f"diverged at {at:.4g} s"
                if at is not None
                else "went non-finite"
            )
            + " (its error metrics are inf; `hil compare` exits 3)."
        )
    lines += [
        "",
        "## Claims",
        "",
        f"| id | rule | `{against}` | `{law}` |",
        "|---|---|---|---|",
    ]
    verdicts = {True: "**holds**", False: "**does not hold**", None: "not run"}
    for c in mine:
        other = theirs.get(c["id"], {"reproduced": None})
        lines.append(
            f"| {c['id']} | {c['rule']} | {verdicts[other['reproduced']]} | {verdicts[c['reproduced']]} |"
        )
    lines += [
        "",
        "## Head to head",
        "",
        f"Each metric as `hil paper` reports it; ✓: `{law}`'s is lower than `{against}`'s, ✗: higher, "
        "=: equal; — : not reached (no settling) or not applicable (no SMDO, no fault).",
        "",
        "| scenario | SMDO | law | " + " | ".join(h for _, h in HEAD_TO_HEAD) + " |",
        "|---|---|---|" + "---|" * len(HEAD_TO_HEAD),
    ]
    for scenario in summary["scenarios"]:
        for smdo in (True, False):
            a, b = index.get((scenario, against, smdo)), index.get((scenario, law, smdo))
            if a is None or b is None:
                continue
            lines.append(
                f"| {scenario} | {format_value(smdo)} | `{against}` | "
                + " | ".join(format_value(a[k]) for k, _ in HEAD_TO_HEAD)
                + " |"
            )
            lines.append(
                f"| | | `{law}` | "
                + " | ".join(f"{format_value(b[k])} {_better(b[k], a[k])}" for k, _ in HEAD_TO_HEAD)
                + " |"
            )
    lines += ["", "### Numbers behind each claim", ""]
    for c in mine:
        lines.append(f"- **{c['id']}** ({format_value(c['reproduced'])}):")
        for n in c["numbers"]:
            lines.append("  - " + ", ".join(f"{k}={format_value(v)}" for k, v in n.items()))
    lines += ["", "## Figures", ""]
    for name, file in figures.items():
        lines += [f"### {name}", "", f"![{name}]({file})", ""]
    return "\n".join(lines) + "\n"
