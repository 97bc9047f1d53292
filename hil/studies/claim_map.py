"""Where the paper's claims hold: every claim decided over a grid of what the paper does not give.

A *claim map* (``hil claim-map hil/campaigns/NAME.toml``) takes the paper's scenarios (every case
each claim needs, :data:`hil.studies.paper.PAPER_SCENARIOS` but the model check), changes them by a
grid of settings, runs every grid point's cases through the batch simulator (:mod:`hil.sim.batch`)
and decides every claim (:func:`hil.studies.claims.evaluate_claims`, the same rules as `hil
paper`) at each point. The settings (``[[axis]]`` of the file):

- ``torque_limit_Nm``: the ``limited`` actuation at that torque limit, reversed (``-limit`` to
  ``+limit``) in the brake chain's full-travel time, as the brakes reverse theirs
  (:func:`hil.core.actuation.brake_envelope`);
- ``slew_time_s``: (after ``torque_limit_Nm``) the time the limited torque takes from 0 to its
  limit: its rate limit is the limit over this time;
- ``inertia_scale``: the plant's ``Ip`` (and the controller's, an exact model) times the heavy set's;
- ``noise_std_Nm``: the white-noise ``tau_d`` of every scenario (0: none);
- ``delay_steps``: the actuation delay of the fault model (6), in steps.

Each axis is checked when the file loads (one line naming the file, the field and the reason, exit
2, before any run): torque limits, slew times and inertia scales above 0, noise levels at or above 0,
delays whole numbers of steps in ``[0, 1000]``, no setting twice, ``slew_time_s`` only after a
``torque_limit_Nm`` axis.

It writes ``DIR/claim_map.json`` (every point's claims and run count), ``DIR/report.md`` (each
claim's answer over the grid, where it changes, and the region where all mapped claims hold
together, if there is one) and one figure per claim.
"""

from __future__ import annotations

import itertools
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from annotated_types import Len
from pydantic import ConfigDict

from hil.config.loading import PACKAGE_DIR, FieldError, data_file, load
from hil.config.scenario import ControllerName, DisturbanceConfig, Scenario
from hil.studies.claims import evaluate_claims
from hil.studies.paper import PAPER_SCENARIOS, _prepare, batch_runs

_STRICT = ConfigDict(extra="forbid", strict=True)
CAMPAIGN_DIR = PACKAGE_DIR / "campaigns"
Setting = Literal["torque_limit_Nm", "slew_time_s", "inertia_scale", "noise_std_Nm", "delay_steps"]


MAX_DELAY_STEPS = 1000  # a delay line longer than a second at 1 kHz is no actuation delay


def _value_problem(setting: str, value: float) -> str | None:
    """Why ``value`` is not a value of the grid ``setting``, or ``None``."""
    if setting in ("torque_limit_Nm", "slew_time_s", "inertia_scale") and not value > 0:
        return f"{setting} must be > 0 (got {value:g})"
    if setting == "noise_std_Nm" and not value >= 0:
        return f"noise_std_Nm must be >= 0 N m (got {value:g})"
    if setting == "delay_steps" and not (value == int(value) and 0 <= value <= MAX_DELAY_STEPS):
        return f"delay_steps must be a whole number of steps in [0, {MAX_DELAY_STEPS}] (got {value:g})"
    return None


@dataclass(frozen=True)
class Axis:
    __pydantic_config__ = _STRICT
    setting: Setting
    values: Annotated[list[float], Len(1, 100)]

    def __post_init__(self) -> None:
        for i, value in enumerate(self.values):
            problem = _value_problem(self.setting, value)
            if problem:
                raise FieldError(f"values.{i}", problem)
        if len(set(self.values)) < len(self.values):
            raise FieldError("values", f"{self.values} repeats a value")


@dataclass(frozen=True)
class ClaimMapInfo:
    __pydantic_config__ = _STRICT
    name: str
    title: str
    quick: bool = False  # each scenario's quick_duration_s
    # "paper": the cases each scenario runs (what the claims need); "all": every controller with and
    # without the SMDO on every scenario (the claims use their own cases among them)
    cases: Literal["paper", "all"] = "paper"


@dataclass(frozen=True)
class ClaimMapSpec:
    __pydantic_config__ = _STRICT
    claim_map: ClaimMapInfo
    axis: Annotated[list[Axis], Len(1, 4)] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.axis:  # a default is not validated: Len(1, 4) alone lets a file without one through
            raise FieldError("axis", "a claim map needs at least one [[axis]] (a setting and its values)")
        seen: list[str] = []
        for i, axis in enumerate(self.axis):
            if axis.setting in seen:
                raise FieldError(
                    f"axis.{i}.setting", f"{axis.setting!r} is already axis {seen.index(axis.setting)}"
                )
            if axis.setting == "slew_time_s" and "torque_limit_Nm" not in seen:
                raise FieldError(
                    f"axis.{i}.setting",
                    "slew_time_s needs a torque_limit_Nm axis before it (it slews that limit)",
                )
            seen.append(axis.setting)


def load_claim_map(name_or_path: str | Path) -> ClaimMapSpec:
    return load(data_file(name_or_path, CAMPAIGN_DIR), ClaimMapSpec)


def with_setting(scenario: Scenario, setting: str, value: float) -> Scenario:
    """The scenario with one grid setting applied."""
    if setting == "torque_limit_Nm":
        return scenario.with_actuation("limited", float(value))
    if setting == "slew_time_s":
        limit = scenario.actuator.torque_limit_Nm
        if scenario.actuator.kind != "limited" or limit is None:
            raise ValueError("slew_time_s needs a torque_limit_Nm axis before it")
        return replace(scenario, actuator=replace(scenario.actuator, torque_rate_Nm_s=limit / value))
    if setting == "inertia_scale":
        inertia = [float(v) * value for v in np.diag(scenario.plant_inertia())]
        return replace(scenario, plant=replace(scenario.plant, inertia_kg_m2=inertia))
    if setting == "noise_std_Nm":
        noise = DisturbanceConfig("white_noise", float(value), scenario.disturbance.sample_time_s)
        return replace(scenario, disturbance=noise if value > 0 else DisturbanceConfig())
    if setting == "delay_steps":
        return replace(scenario, scenario=replace(scenario.scenario, actuation_delay_steps=int(value)))
    raise ValueError(f"unknown setting {setting!r}")


def mapped_scenarios(quick: bool, all_cases: bool = False) -> list[Scenario]:
    scenarios = [s for s in (_prepare(n, quick) for n in PAPER_SCENARIOS) if s.model_check is None]
    if all_cases:
        controllers: list[ControllerName] = ["fpbsmc", "smc", "bsmc", "pbc"]
        scenarios = [
            replace(s, scenario=replace(s.scenario, controllers=controllers, observer=[True, False]))
            for s in scenarios
        ]
    return scenarios


def run_claim_map(spec: ClaimMapSpec, out: Path, log: Callable[[str], object] = print) -> dict:
    """Decide every claim at every grid point; write the report, the JSON and the figures."""
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    base = mapped_scenarios(spec.claim_map.quick, spec.claim_map.cases == "all")
    names = [a.setting for a in spec.axis]
    points = []
    runs_total = 0
    for values in itertools.product(*(a.values for a in spec.axis)):
        scenarios = base
        for setting, value in zip(names, values, strict=True):
            scenarios = [with_setting(s, setting, value) for s in scenarios]
        runs, windows = batch_runs(scenarios)
        runs_total += len(runs)
        claims = evaluate_claims(runs, windows)
        points.append(
            {
                "settings": dict(zip(names, values, strict=True)),
                "runs": len(runs),
                "claims": {c["id"]: c["reproduced"] for c in claims if c["reproduced"] is not None},
                "peak_applied_torque_Nm": max(r["peak_applied_torque_Nm"] for r in runs),
                "finite_fraction": sum(bool(r["finite"]) for r in runs) / len(runs),
            }
        )
        log(f"  {dict(zip(names, values, strict=True))}: {len(runs)} runs")
    result = {
        "name": spec.claim_map.name,
        "title": spec.claim_map.title,
        "axes": {a.setting: a.values for a in spec.axis},
        "runs": runs_total,
        "wall_time_s": time.perf_counter() - started,
        "points": points,
    }
    (out / "claim_map.json").write_text(json.dumps(result, indent=2))
    figures = claim_figures(result, out)
    (out / "report.md").write_text(render_claim_map(result, figures))
    return result


def claim_ids(result: dict) -> list[str]:
    return list(dict.fromkeys(cid for p in result["points"] for cid in p["claims"]))


def _changes(result: dict, cid: str) -> list[str]:
    """Where the claim's answer changes along each axis, the other settings held (first point each)."""
    axes = result["axes"]
    lines = []
    by_settings = {tuple(p["settings"].values()): p["claims"].get(cid) for p in result["points"]}
    names = list(axes)
    for k, name in enumerate(names):
        values = axes[name]
        flips = set()
        for key, answer in by_settings.items():
            i = values.index(key[k])
            if i + 1 < len(values):
                nxt = key[:k] + (values[i + 1],) + key[k + 1 :]
                if nxt in by_settings and by_settings[nxt] != answer:
                    flips.add((values[i], values[i + 1]))
        if flips:
            lines.append(f"{name}: " + ", ".join(f"{a:g}→{b:g}" for a, b in sorted(flips)))
    return lines


def region_together(result: dict) -> list[dict]:
    """The grid points where every mapped claim holds."""
    ids = claim_ids(result)
    return [p["settings"] for p in result["points"] if all(p["claims"].get(c) for c in ids)]


def render_claim_map(result: dict, figures: dict[str, str]) -> str:
    ids = claim_ids(result)
    points = result["points"]
    together = region_together(result)
    best = max(points, key=lambda p: sum(bool(v) for v in p["claims"].values()))
    most = sum(bool(v) for v in best["claims"].values())
    lines = [
        f"# Claim map: {result['title']}",
        "",
        f"{result['runs']} runs at {len(points)} grid points in {result['wall_time_s']:.0f} s "
        f"(axes: {', '.join(f'{k} {v}' for k, v in result['axes'].items())}). The claims are decided by the "
        "rules of `hil paper` at every point; the model check (IV-A1) is not part of the map.",
        "",
        "**Where the claims hold together:** "
        + (
            f"{len(together)} of {len(points)} points: " + "; ".join(str(s) for s in together[:10])
            if together
            else f"nowhere on this grid. The most claims at once: {most} of {len(ids)}, at {best['settings']}"
        ),
        "",
        "| claim | holds at | where its answer changes |",
        "|---|---|---|",
    ]
    for cid in ids:
        held = sum(1 for p in points if p["claims"].get(cid))
        lines.append(f"| {cid} | {held}/{len(points)} | {'; '.join(_changes(result, cid)) or 'nowhere'} |")
    lines += ["", "## Figures", ""]
    for cid, file in figures.items():
        lines += [f"### {cid}", "", f"![{cid}]({file})", ""]
    return "\n".join(lines) + "\n"


def claim_figures(result: dict, out: Path) -> dict[str, str]:
    """One figure per claim: its answer (held / not) over the grid's first two axes, one panel per
    combination of the others."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes = result["axes"]
    names = list(axes)
    x_name = names[0]
    y_name = names[1] if len(names) > 1 else None
    rest = names[2:]
    panels = list(itertools.product(*(axes[n] for n in rest))) or [()]
    figures = {}
    for cid in claim_ids(result):
        fig, grid = plt.subplots(
            1, len(panels), figsize=(3.2 * len(panels) + 1, 3.0), squeeze=False, constrained_layout=True
        )
        for j, fixed in enumerate(panels):
            ys = axes[y_name] if y_name else [0]
            image = np.full((len(ys), len(axes[x_name])), np.nan)
            for p in result["points"]:
                s = p["settings"]
                if any(s[n] != v for n, v in zip(rest, fixed, strict=True)):
                    continue
                iy = ys.index(s[y_name]) if y_name else 0
                answer = p["claims"].get(cid)
                image[iy, axes[x_name].index(s[x_name])] = np.nan if answer is None else float(answer)
            ax = grid[0, j]
            ax.imshow(image, origin="lower", cmap="RdYlGn", vmin=0, vmax=1, aspect="auto")
            ax.set_xticks(range(len(axes[x_name])), [f"{v:g}" for v in axes[x_name]], rotation=60, fontsize=6)
            ax.set_yticks(range(len(ys)), [f"{v:g}" for v in ys], fontsize=6)
            ax.set_xlabel(x_name, fontsize=7)
            if y_name:
                ax.set_ylabel(y_name, fontsize=7)
            ax.set_title(", ".join(f"{n}={v:g}" for n, v in zip(rest, fixed, strict=True)) or cid, fontsize=7)
        fig.suptitle(f"{cid}: green holds, red does not", fontsize=8)
        path = out / f"{cid}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        figures[cid] = path.name
    return figures


def summary_line(result: dict) -> str:
    together = region_together(result)
    return (
        f"{result['runs']} runs, {len(result['points'])} points, {result['wall_time_s']:.0f} s; "
        f"claims hold together at {len(together)} points"
    )


__all__: Sequence[str] = ("load_claim_map", "run_claim_map", "region_together", "with_setting")
