"""`hil paper`: every experiment of SPEC section 8, its metrics, figures and claims.

Writes ``DIR/report.md``, ``DIR/summary.json`` (``runs``, ``claims`` and ``variants``) and one PNG per
scenario. Scenarios run in parallel worker processes (one per core by default).

The main runs (figures, the runs table) are those of the first actuation asked for, with each
scenario's own breach policy. The claims are then decided again, with the same rules, by the batch
simulator (:mod:`hil.sim.batch`, equal to the scalar runs to 1e-9) under every actuation asked for
(``ideal``, ``limited``, ``brakes``: :mod:`hil.core.actuation`) and under both funnel breach
policies (``reset``, ``clamp``), and once more with PBC at a step where it is stable.

**PBC's stable step.** Near ``e4 = 0``, once ``rho`` has settled to ``rho_inf`` (``gamma' = 0``),
``eps' = T(e4/rho)`` is ``kappa' e4`` to first order, with ``kappa' = (1 + 1/sigma)/rho_inf`` (``dT/de'``
at ``e' = 0`` over ``rho``), and (57) on the nominal plant ``Ip de2/dt = tau`` (its gyroscopic term
cancelled) is the linear loop ``d2e4/dt2 = -b de4/dt - a e4`` with

    b = k4 + k5,   a = kappa'^2 + k4 k5.

The law samples ``(e4, de4)`` every step ``h`` and holds its torque over the step (a zero-order
hold, the double integrator integrated exactly), and the fault model (6) delays it by ``d`` steps.
The one-step map of ``(e4, de4)`` and the ``d`` torques in the delay line
(:func:`pbc_linear_map`) is stable if and only if its spectral radius is below 1. Without delay it
is ``[[1 - a h^2/2, h - b h^2/2], [-a h, 1 - b h]]``, with determinant ``1 - b h + a h^2/2`` and trace
``2 - b h - a h^2/2``; Jury's conditions (``|det| < 1``, ``1 + det > |trace|``) reduce to ``h < 2/b``
and

    h < 2 b / a = 2 (k4 + k5) / (kappa'^2 + k4 k5)                      (necessary and sufficient)

for the linearisation. (Per eigenvalue, ``ln|z| / h = -b/2 + a h/4 + O(h^2)``: the hold removes
``a h / 4``, about ``kappa'^2 h / 4``, of each eigenvalue's damping ``(k4 + k5)/2``.) Table I (``k4 8,
k5 12, rho_inf 0.002, sigma 1``): ``h < 4.0e-5 s``; Table II (``10, 10, 0.005``): ``h < 2.5e-4 s``; at
h = 1 ms both are far past it. With a delay the bound is found from the spectral radius
(:func:`pbc_stability_bound`). An earlier reading, ``h < (k4 + k5) rho_inf^2 / 4``, counted
``kappa'^2 h / 2`` per eigenvalue and was sufficient only, a factor 2 below the bound.

The bound is asymptotic: it holds once ``rho`` is near ``rho_inf`` (early on, a wide funnel has a
small ``kappa'`` and is stable at longer steps), which is why a 10 s IV-B1 run (``rho`` decays at
``l2 = 1``/s) can stay bounded at steps somewhat past it: the growth rate past the bound,
``(k4 + k5)(h/h_max - 1)/2`` per second, starts only once ``rho`` is small enough. The SMDO (when on)
adds its own loop; the bound is that of the law alone. ``tests/test_claims.py`` checks the bound
against runs of the in-process simulator with the funnel at ``rho_inf`` from the start: the error
decays at 0.9 of the bound and grows until it breaches at 1.1 of it, both at the predicted rates.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any, cast

import numpy as np

from hil.config.scenario import Scenario, cases, load_scenario
from hil.core.actuation import ACTUATIONS, Actuation
from hil.core.performance import BreachPolicy
from hil.io.provenance import git_revision, package_versions
from hil.sim.batch import BatchCase, BatchSimulator, batch_key
from hil.sim.metrics import compute_metrics
from hil.sim.simulator import SimulationResult, simulate
from hil.studies.claims import evaluate_claims
from hil.studies.model_check import compare_models, model_check_figure

PAPER_SCENARIOS = (
    "iv_a1_model_check",
    "iv_a2_fault_model",
    "iv_b1_no_faults",
    "iv_b2_fault_a",
    "iv_b2_fault_b",
    "iv_b2_fault_c",
    "iv_b2_fault_d",
    "iv_b3_chirp",
)


POLICIES: tuple[BreachPolicy, ...] = ("reset", "clamp")
# the steps PBC may run at, largest first (each divides 1 ms)
PBC_STEPS = (1e-3, 5e-4, 2e-4, 1e-4, 5e-5, 2e-5, 1e-5, 5e-6, 2e-6, 1e-6)


def pbc_linear_map(k4: float, k5: float, kappa: float, step_s: float, delay_steps: int = 0) -> np.ndarray:
    """The one-step map of PBC's linearised error loop (module docstring): the state ``(e4, de4)``
    and, with a delay of ``d`` steps, the ``d`` torques (per unit ``Ip``) still in the delay line,
    newest first. The torque computed on a step is ``-a e4 - b de4``; the one applied is that of
    ``d`` steps before, held over the step."""
    a, b, h, d = kappa**2 + k4 * k5, k4 + k5, step_s, delay_steps
    n = 2 + d
    law = np.zeros(n)
    law[:2] = -a, -b
    applied = law if d == 0 else np.eye(n)[n - 1]
    m = np.zeros((n, n))
    m[0] = np.eye(n)[0] + h * np.eye(n)[1] + h * h / 2 * applied
    m[1] = np.eye(n)[1] + h * applied
    if d:
        m[2] = law
        for i in range(3, n):
            m[i, i - 1] = 1.0
    return m


def pbc_kappa(scenario: Scenario) -> float:
    """``kappa' = (dT/de')/rho`` at ``e' = 0``, ``rho = rho_inf``: ``(1 + 1/sigma) / rho_inf``."""
    g = scenario.gains.pbc
    return (1.0 + 1.0 / g.sigma) / g.rho_inf


def _spectral_radius(matrix: np.ndarray) -> float:
    return float(np.abs(np.linalg.eigvals(matrix)).max())


def pbc_stability_bound(scenario: Scenario) -> float:
    """The largest step (s) at which the sampled PBC's linearised loop is stable (module docstring):
    ``2 (k4 + k5) / (kappa'^2 + k4 k5)`` without delay, else where the spectral radius of
    :func:`pbc_linear_map` at the scenario's actuation delay first reaches 1 (bisection, 1e-9
    relative)."""
    g, kappa, d = scenario.gains.pbc, pbc_kappa(scenario), scenario.scenario.actuation_delay_steps
    b = g.k4 + g.k5
    undelayed = min(2 * b / (kappa**2 + g.k4 * g.k5), 2 / b)
    if d == 0:
        return undelayed
    low, high = 0.0, undelayed  # stable at low; a delay only lowers the bound
    while high - low > 1e-9 * undelayed:
        middle = (low + high) / 2
        if _spectral_radius(pbc_linear_map(g.k4, g.k5, kappa, middle, d)) < 1.0:
            low = middle
        else:
            high = middle
    return low


def pbc_stable_step(scenario: Scenario) -> float:
    """The largest of :data:`PBC_STEPS` below the stability bound."""
    bound = pbc_stability_bound(scenario)
    return next((h for h in PBC_STEPS if h < bound), PBC_STEPS[-1])


def _prepare(name: str, quick: bool, actuation: str = "ideal") -> Scenario:
    scenario = load_scenario(name)
    if quick and scenario.scenario.quick_duration_s is not None:
        scenario = scenario.with_duration(scenario.scenario.quick_duration_s)
    if actuation != "ideal":
        scenario = scenario.with_actuation(cast(Actuation, actuation))
    return scenario


def with_policy(scenario: Scenario, policy: BreachPolicy) -> Scenario:
    """The scenario with both funnel laws (FPBSMC, PBC) on the breach ``policy``."""
    gains = scenario.gains
    return replace(
        scenario,
        gains=replace(
            gains,
            fpbsmc=replace(gains.fpbsmc, breach_policy=policy),
            pbc=replace(gains.pbc, breach_policy=policy),
        ),
    )


def with_step(scenario: Scenario, step_s: float) -> Scenario:
    return replace(scenario, scenario=replace(scenario.scenario, step_s=step_s))


def batch_runs(scenarios: Sequence[Scenario], only: str | None = None) -> tuple[list[dict], dict[str, dict]]:
    """Every case of ``scenarios`` (or only the controller ``only``) through the batch simulator:
    the metrics dicts, and the IV-A2 error windows (that scenario's SMC run recorded)."""
    all_cases = [
        BatchCase(sc, c, o)
        for sc in scenarios
        if sc.model_check is None
        for c, o in cases(sc)
        if only in (None, c)
    ]
    groups: dict[tuple[object, ...], list[int]] = {}
    for i, case in enumerate(all_cases):
        groups.setdefault(batch_key(case), []).append(i)
    metrics: list[dict] = [{} for _ in all_cases]
    windows: dict[str, dict] = {}
    for members in groups.values():
        group = [all_cases[i] for i in members]
        record = any(c.scenario.scenario.name == "iv_a2_fault_model" for c in group)
        result = BatchSimulator(group, record=record).run()
        for j, i in enumerate(members):
            metrics[i] = result.metrics[j]
            case = all_cases[i]
            if record and case.scenario.scenario.name == "iv_a2_fault_model" and case.controller == "smc":
                run = result.member(j)
                mask = case.scenario.axes_mask
                windows["iv_a2_fault_model"] = {
                    "before": _error_window(run, mask, 0.3, 0.5),
                    "after": _error_window(run, mask, 0.5, 1.0),
                }
    return metrics, windows


def _model_check_numbers(actuation: str, policy: BreachPolicy | None, quick: bool) -> dict:
    """IV-A1's numbers with its closed loop under ``actuation`` and ``policy`` (``None``: the
    scenario's own). The open loop is the same torque doublet on both models under every actuation
    (it compares the models, with no actuator in between)."""
    scenario = _prepare("iv_a1_model_check", quick, actuation)
    if policy is not None:
        scenario = with_policy(scenario, policy)
    return cast(dict, compare_models(scenario)["numbers"])


def claim_variants(
    names: Sequence[str], quick: bool, actuations: Sequence[str], jobs: int | None = None
) -> dict[str, dict]:
    """The claims decided again under every actuation and breach policy, and with PBC at its stable
    step (ideal actuation, the scenarios' own policy): ``{label: {"claims", "runs", ...}}``. Each
    variant is decided entirely under its own actuation and policy, IV-A1's closed loop included
    (its model check runs once per variant, in parallel)."""
    variants: dict[str, dict] = {}
    keys: list[tuple[str, BreachPolicy | None]] = [(a, p) for a in actuations for p in POLICIES]
    keys.append(("ideal", None))
    checks: dict[tuple[str, BreachPolicy | None], dict] = {}
    if "iv_a1_model_check" in names:
        with ProcessPoolExecutor(max_workers=jobs or os.cpu_count() or 1) as pool:
            futures = {key: pool.submit(_model_check_numbers, key[0], key[1], quick) for key in keys}
            checks = {key: future.result() for key, future in futures.items()}
    base = [_prepare(n, quick) for n in names]
    for actuation in actuations:
        for policy in POLICIES:
            scenarios = [with_policy(_prepare(n, quick, actuation), policy) for n in names]
            runs, windows = batch_runs(scenarios)
            if (actuation, policy) in checks:
                windows["iv_a1_model_check"] = checks[(actuation, policy)]
            variants[f"{actuation}/{policy}"] = {
                "actuation": actuation,
                "breach_policy": policy,
                "claims": evaluate_claims(runs, windows),
                "runs": runs,
            }
    runs, windows = batch_runs(base)
    steps = {sc.scenario.name: pbc_stable_step(sc) for sc in base if "pbc" in sc.scenario.controllers}
    fine, _ = batch_runs(
        [with_step(sc, steps[sc.scenario.name]) for sc in base if sc.scenario.name in steps], "pbc"
    )
    merged = [r for r in runs if r["controller"] != "pbc"] + fine
    if ("ideal", None) in checks:
        windows["iv_a1_model_check"] = checks[("ideal", None)]
    variants["ideal/PBC at its stable step"] = {
        "actuation": "ideal",
        "breach_policy": "scenario",
        "pbc_step_s": steps,
        "pbc_stability_bound_s": {
            sc.scenario.name: pbc_stability_bound(sc) for sc in base if sc.scenario.name in steps
        },
        "claims": evaluate_claims(merged, windows),
        "runs": fine,
    }
    return variants


def _run_scenario(
    name: str, quick: bool, actuation: str = "ideal"
) -> tuple[str, dict | list[SimulationResult], float]:
    """Run every case of a scenario; a ``[model_check]`` scenario runs the IV-A1 comparison instead."""
    scenario = _prepare(name, quick, actuation)
    start = time.perf_counter()
    if scenario.model_check is not None:
        return name, compare_models(scenario), time.perf_counter() - start
    results = [simulate(scenario, c, o) for c, o in cases(scenario)]
    return name, results, time.perf_counter() - start


def _error_window(result: SimulationResult, axis_mask: np.ndarray, t0: float, t1: float) -> float:
    window = (result.time >= t0) & (result.time < t1)
    return float(np.abs(result.error[window][:, axis_mask.astype(bool)]).max())


def run_paper(
    out: Path,
    quick: bool = False,
    jobs: int | None = None,
    names: Sequence[str] = PAPER_SCENARIOS,
    log: Callable[[str], object] = print,
    actuations: Sequence[str] = tuple(ACTUATIONS),
) -> dict:
    """Run the experiments, write the report; return the summary dict. The main runs are under
    ``actuations[0]``; the claims are decided again under each of ``actuations``."""
    for kind in actuations:
        if kind not in ACTUATIONS:
            raise ValueError(f"unknown actuation {kind!r}; choose from {sorted(ACTUATIONS)}")
    primary = actuations[0]
    from hil.studies.plots import scenario_figure

    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    jobs = jobs or min(len(names), os.cpu_count() or 1)
    runs: list[dict[str, Any]] = []
    windows: dict[str, dict] = {}
    figures: dict[str, str] = {}
    timing: dict[str, float] = {}
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(_run_scenario, name, quick, primary) for name in names]
        for future in futures:
            name, results, seconds = future.result()
            scenario = _prepare(name, quick, primary)
            timing[name] = seconds
            if scenario.model_check is not None:
                assert isinstance(results, dict), "a [model_check] scenario returns its comparison"
                windows[name] = results["numbers"]
                figures[name] = model_check_figure(scenario, results, out / f"{name}.png").name
                log(f"  {name}: model comparison in {seconds:.1f} s")
                continue
            assert isinstance(results, list), "any other scenario returns its runs"
            for result in results:
                runs.append(compute_metrics(scenario, result))
            if name == "iv_a2_fault_model":
                windows[name] = {
                    "before": _error_window(results[0], scenario.axes_mask, 0.3, 0.5),
                    "after": _error_window(results[0], scenario.axes_mask, 0.5, 1.0),
                }
            figures[name] = scenario_figure(scenario, results, out / f"{name}.png").name
            log(f"  {name}: {len(results)} runs in {seconds:.1f} s")
    claims = evaluate_claims(runs, windows)
    log("  deciding the claims again under each actuation and breach policy, and PBC at its stable step")
    variants = claim_variants(names, quick, actuations, jobs)
    summary = {
        "quick": quick,
        "actuation": primary,
        "git_revision": git_revision(),
        "packages": package_versions(),
        "wall_time_s": time.perf_counter() - started,
        "scenario_time_s": timing,
        "runs": runs,
        "model_check": windows.get("iv_a1_model_check"),
        "claims": claims,
        "variants": variants,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    (out / "report.md").write_text(render_report(summary, figures))
    return summary


def format_value(value: object) -> str:
    """A metric or a decision in a report's table: 3 significant figures, yes/no, or a dash."""
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.3g}"
    return str(value)


_VERDICT = {True: "**yes**", False: "**no**", None: "not run"}


def _cell(text: str) -> str:
    """Text for a Markdown table cell: its pipes (``|e|``) escaped."""
    return text.replace("|", "\\|")


_SHORT = {True: "yes", False: "no", None: "—"}


def _claims_section(summary: dict) -> list[str]:
    claims = summary["claims"]
    lines = [
        "## Claims",
        "",
        f"Main runs: actuation `{summary.get('actuation', 'ideal')}`, each scenario's own breach policy. "
        "*Kind*: a *controller test* cannot tell the models apart, however it comes out. ‡: a rule set or "
        "changed after its numbers were seen (its old rule and decision are below).",
        "",
        "| id | claim | rule | kind | reproduced |",
        "|---|---|---|---|---|",
    ]
    for c in claims:
        mark = " ‡" if c.get("rule_set_after_numbers") else ""
        lines.append(
            f"| {c['id']}{mark} | {_cell(c['text'])} | {_cell(c['rule'])} | {c.get('kind', 'claim')} | {_VERDICT[c['reproduced']]} |"
        )
    mended = [c for c in claims if c.get("old")]
    if mended:
        lines += [
            "",
            "### Rules mended, the old decision beside the new",
            "",
            "| id | old rule | old decision | new decision | why it changed |",
            "|---|---|---|---|---|",
        ]
        for c in mended:
            o = c["old"]
            lines.append(
                f"| {c['id']} | {_cell(o['rule'])} | {_SHORT[o['reproduced']]} | {_SHORT[c['reproduced']]} | {_cell(o['reason'])} |"
            )
    return lines


def _variants_section(summary: dict) -> list[str]:
    variants = summary.get("variants") or {}
    if not variants:
        return []
    labels = list(variants)
    ids = [c["id"] for c in summary["claims"]]
    decided = {label: {c["id"]: c["reproduced"] for c in v["claims"]} for label, v in variants.items()}
    actuations = list(
        dict.fromkeys(v["actuation"] for v in variants.values() if v["breach_policy"] != "scenario")
    )
    lines = [
        "",
        "## Claims under each actuation and breach policy",
        "",
        "The same rules on batch runs (equal to the scalar runs to 1e-9). *ideal*: the paper's unlimited "
        "torque; *limited*: the torque clipped and slewed to the brakes' envelope at trim; *brakes*: the "
        "torque allocated to the two brakes (docs/nine-dof.md, Brake actuation). *reset*/*clamp*: the "
        "funnel breach policy of FPBSMC and PBC. *reset = clamp*: the two policies give the same decision.",
        "",
        "| id | " + " | ".join(labels) + " | " + " | ".join(f"{a}: reset = clamp" for a in actuations) + " |",
        "|---|" + "---|" * (len(labels) + len(actuations)),
    ]
    for cid in ids:
        cells = [_SHORT[decided[label].get(cid)] for label in labels]
        same = [
            _SHORT[decided[f"{a}/reset"].get(cid) == decided[f"{a}/clamp"].get(cid)]
            for a in actuations
            if f"{a}/reset" in decided and f"{a}/clamp" in decided
        ]
        lines.append(f"| {cid} | " + " | ".join(cells) + " | " + " | ".join(same) + " |")
    lines += [
        "",
        "Claims reproduced: "
        + ", ".join(
            f"{label} {sum(1 for v in decided[label].values() if v)}/{len(decided[label])}"
            for label in labels
        )
        + ".",
    ]
    stable = variants.get("ideal/PBC at its stable step")
    if stable:
        lines += [
            "",
            "### PBC at its stable step",
            "",
            "The sampled PBC's linearised loop (at `e4 = 0`, `rho = rho_inf`, its torque held over each step "
            "and delayed by the scenario's actuation delay) is stable if and only if "
            "`h < 2 (k4 + k5) / (kappa'^2 + k4 k5)`, `kappa' = (1 + 1/sigma) / rho_inf`: necessary and "
            "sufficient for the linearisation, the law alone (derived in `hil/studies/paper.py`, checked "
            "against runs in `tests/test_claims.py`). Its runs at the largest step below that bound:",
            "",
            "| scenario | bound (s) | step (s) | SMDO | peak after onset | RMS after Tf | final | outside (s) | diverged at (s) |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in stable["runs"]:
            name = r["scenario"]
            lines.append(
                f"| {name} | {format_value(stable['pbc_stability_bound_s'][name])} | {format_value(stable['pbc_step_s'][name])} "
                f"| {format_value(r['smdo'])} | {format_value(r['peak_error_after_onset_rad'])} | {format_value(r['rms_error_after_tf_rad'])} "
                f"| {format_value(r['final_error_rad'])} | {format_value(r['time_outside_bound_s'])} | {format_value(r['diverged_at_s'])} |"
            )
    return lines


def _runs_section(summary: dict) -> list[str]:
    lines = [
        "",
        "## Runs",
        "",
        "Errors on the controlled axis (yaw), in rad. *Peak after onset*: after the first fault starts. "
        "*Final*: max |e| over the last second. *Outside*: time outside the prescribed bound F(t). "
        "*Breaches*: steps on which the law's own funnel was breached; under the `reset` policy each "
        "restarted the funnel (*resets*), and such a run counts as breached however bounded it stays; "
        "a † marks a metric measured wholly after the first breach. *Diverged*: the first time an error "
        "exceeded a full turn (such a run is never finite). *Torque*: peak commanded / peak applied, N m. "
        "*D̂ err*: RMS(D̂ − D_fault) / RMS(D_fault).",
        "",
        "| scenario | controller | SMDO | peak | peak after onset | RMS after Tf | final | settling (s) "
        "| outside (s) | breaches (resets, first at s) | diverged (s) | torque | D̂ err |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in summary["runs"]:
        marked = set(r.get("after_first_breach", []))

        def cell(key: str, run: dict = r, marked: set = marked) -> str:
            return format_value(run[key]) + (" †" if key in marked else "")

        breach = str(r["breach_steps"])
        if r.get("breached"):
            breach += f" ({r['funnel_resets']}, {format_value(r['first_breach_s'])})"
        lines.append(
            f"| {r['scenario']} | {r['controller']} | {format_value(r['smdo'])} | {cell('peak_error_rad')} "
            f"| {cell('peak_error_after_onset_rad')} | {cell('rms_error_after_tf_rad')} | {cell('final_error_rad')} "
            f"| {cell('settling_time_s')} | {cell('time_outside_bound_s')} | {breach} | {format_value(r.get('diverged_at_s'))} "
            f"| {format_value(r['peak_torque_Nm'])} / {format_value(r.get('peak_applied_torque_Nm'))} "
            f"| {format_value(r['fault_estimate_relative_error'])} |"
        )
    return lines


def render_report(summary: dict, figures: dict[str, str]) -> str:
    claims = summary["claims"]
    reproduced = sum(1 for c in claims if c["reproduced"])
    late = [c["id"] for c in claims if c.get("rule_set_after_numbers")]
    lines = [
        "# Reproduction of the paper's simulation experiments",
        "",
        f"Generated by `hil paper{' --quick' if summary['quick'] else ''}` at git revision "
        f"`{summary['git_revision']}` in {summary['wall_time_s']:.0f} s."
        + (" Quick mode shortens runs (see each scenario's `quick_duration_s`)." if summary["quick"] else ""),
        "",
        f"**{reproduced} of {len(claims)} claims reproduce** (main runs). Every rule was fixed before its "
        f"numbers were seen except {', '.join(late) or 'none'} (marked ‡), whose rules were set or changed "
        "after; their old decisions are listed beside the new. A claim that does not reproduce is listed as "
        "such. Readings of the paper (errata E1-E4) are in `docs/readings.md`.",
        "",
    ]
    lines += _claims_section(summary)
    lines += _variants_section(summary)
    lines += ["", "### Numbers behind each claim (main runs)", ""]
    for c in claims:
        lines.append(f"- **{c['id']}** ({format_value(c['reproduced'])}):")
        for n in c["numbers"]:
            lines.append("  - " + ", ".join(f"{k}={format_value(v)}" for k, v in n.items()))
    lines += _runs_section(summary)
    model_check = summary.get("model_check")
    if model_check:
        lines += [
            "",
            "## IV-A1: 9-DOF against second-order yaw (Fig. 5)",
            "",
            "Heavy parameter set, trimmed glide. Yaw relative to its initial value, in rad. Main runs: the "
            f"closed loop under actuation `{summary.get('actuation', 'ideal')}` (each column of the claims under "
            "each actuation ran its own); the open loop is the same torque doublet on both models, with no "
            "actuator between. The closed-loop reading is a controller test.",
            "",
            "| comparison | RMS difference | max difference | second-order peak | 9-DOF peak | consistent |",
            "|---|---|---|---|---|---|",
        ]
        for kind, n in model_check.items():
            lines.append(
                f"| {kind.replace('_', ' ')} | {format_value(n['rms_difference_rad'])} | {format_value(n['max_difference_rad'])} | "
                f"{format_value(n['second_order_peak_rad'])} | {format_value(n['nine_dof_peak_rad'])} | {format_value(n['consistent'])} |"
            )
    lines += ["", "## Figures", ""]
    for name, file in figures.items():
        lines += [f"### {name}", "", f"![{name}]({file})", ""]
    return "\n".join(lines) + "\n"
