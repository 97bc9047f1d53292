"""``DIR/report.md`` of a campaign: summary tables and robustness figures.

For every sweep: each controller's share of runs that keep the prescribed bound and its error
statistics over the whole grid; per scenario (fault), the mean and spread over the seeds and the
controller with the smallest mean error; for every numeric axis that varies (fault scale, delay,
jitter, inertia scale), the share that keeps the bound against it; a heat map when both the fault
scale and the delay vary. The numbers come from ``results.csv``; nothing is tuned or hidden.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any, Protocol

import numpy as np

NUMERIC_AXES = ("fault_scale", "delay_ms", "jitter_ms", "inertia_scale")
NOMINAL = {"fault_scale": 1.0, "delay_ms": 0.0, "jitter_ms": 0.0, "inertia_scale": 1.0, "netem": "none"}
AXIS_LABEL = {
    "fault_scale": "fault scale (x the scenario's fault)",
    "delay_ms": "command delay (ms)",
    "jitter_ms": "command jitter (ms)",
    "inertia_scale": "controller Ip / plant Ip",
    "netem": "command link netem options",
}


class _CampaignInfo(Protocol):
    @property
    def name(self) -> str: ...
    @property
    def title(self) -> str: ...
    @property
    def metrics(self) -> Sequence[str]: ...


class _Sweep(Protocol):
    @property
    def name(self) -> str: ...
    @property
    def set(self) -> Mapping[str, Sequence[Any]]: ...


class ReportSpec(Protocol):
    """What the report reads of a :class:`hil.studies.campaign.CampaignSpec` (not imported here:
    that module imports this one)."""

    @property
    def campaign(self) -> _CampaignInfo: ...
    @property
    def sweep(self) -> Sequence[_Sweep]: ...


Value = float | str | None  # a cell of results.csv: a number, a text axis, or missing


def label(row: dict) -> str:
    return row["controller"] + (" + SMDO" if row["smdo"] else "")


def _number(value: Value) -> float:
    return math.nan if value is None else float(value)


def _fmt(value: Value, digits: int = 3) -> str:
    if isinstance(value, str):
        return f"`{value}`"
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.{digits}g}"


def _stats(rows: list[dict], metric: str) -> dict:
    values = np.array([_number(r.get(metric)) for r in rows], dtype=float)
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return {"mean": math.nan, "sd": math.nan, "median": math.nan, "p95": math.nan}
    return {
        "mean": float(finite.mean()),
        "sd": float(finite.std(ddof=1)) if finite.size > 1 else 0.0,
        "median": float(np.median(finite)),
        "p95": float(np.percentile(finite, 95)),
    }


def _kept(rows: list[dict]) -> float:
    return sum(bool(r["keeps_bound"]) for r in rows) / len(rows) if rows else math.nan


def _group(rows: list[dict], *keys: str) -> dict[tuple[Any, ...], list[dict]]:
    groups: dict[tuple[Any, ...], list[dict]] = defaultdict(list)
    for r in rows:
        groups[tuple(r[k] if k != "label" else label(r) for k in keys)].append(r)
    return groups


def write_report(spec: ReportSpec, rows: list[dict], manifest: dict, out: Path) -> Path:
    info = spec.campaign
    metric = "rms_error_after_tf_rad" if "rms_error_after_tf_rad" in info.metrics else info.metrics[0]
    lines = [
        f"# Campaign `{info.name}`" + (f": {info.title}" if info.title else ""),
        "",
        f"- Spec: `{manifest['spec']}`",
        f"- Runs: **{manifest['runs']}** in {manifest['batches']} vectorised batches "
        f"({manifest['batches_computed']} computed in this invocation, {manifest['batches_reused']} reused "
        "from an earlier, interrupted one)",
        f"- Where: {manifest['where']}; wall time of this invocation {manifest['wall_s']:.1f} s"
        + (
            f", {manifest['aggregate_speed_x']:.0f} simulated seconds per wall-clock second"
            if manifest["aggregate_speed_x"]
            else ""
        ),
        "- **Keeps the bound**: finite, and the tracking error inside the prescribed bound "
        "`-F(t) < e < F(t)` of (25)-(26) (the FPBSMC's `F(t)` of the scenario's gains, for every "
        "controller, as in the paper's figures) at every step of the run.",
        f"- Error statistic: `{metric}` over the tracked axes, in rad.",
        "",
    ]
    figures = 0
    for sweep in spec.sweep:
        subset = [r for r in rows if r["sweep"] == sweep.name]
        if not subset:
            continue
        lines += [f"## Sweep `{sweep.name}` ({len(subset)} runs)", ""]
        numeric_settings = [k for k, v in sweep.set.items() if all(isinstance(x, int | float) for x in v)]
        varying = {axis: sorted({r[axis] for r in subset}) for axis in (*NUMERIC_AXES, *numeric_settings)}
        # text axes (netem options, text settings): in the order the spec lists them
        text_settings = [k for k in sweep.set if k not in numeric_settings]
        varying |= {axis: list(dict.fromkeys(r[axis] for r in subset)) for axis in ("netem", *text_settings)}
        varying = {a: v for a, v in varying.items() if len(v) > 1}
        seeds = len({r["seed"] for r in subset})
        settings = "".join(f", `{k}` {v}" for k, v in sweep.set.items() if k not in varying)
        lines += [
            f"Axes: scenario {sorted({r['scenario'] for r in subset})}{settings}, "
            f"faults {sorted({r['fault'] for r in subset})}, "
            + ", ".join(f"{a} {v}" for a, v in varying.items())
            + (", " if varying else "")
            + f"{seeds} seed(s).",
            "",
            "### Over the whole grid",
            "",
            f"| controller | runs | keeps the bound | finite | median {metric} | p95 | mean |",
            "|---|---|---|---|---|---|---|",
        ]
        for (name,), group in sorted(_group(subset, "label").items()):
            s = _stats(group, metric)
            finite = sum(bool(r.get("finite", True)) for r in group) / len(group)
            lines.append(
                f"| {name} | {len(group)} | {_kept(group):.0%} | {finite:.0%} | {_fmt(s['median'])} "
                f"| {_fmt(s['p95'])} | {_fmt(s['mean'])} |"
            )
        lines.append("")
        # per scenario and fault set
        scen_keys = sorted({(r["scenario"], r["fault"]) for r in subset})
        if len(scen_keys) > 1 or seeds > 1:
            lines += [
                "### Per scenario: mean ± sd over the seeds (share keeping the bound)",
                "",
                "| scenario | fault | "
                + " | ".join(sorted({label(r) for r in subset}))
                + " | smallest mean |",
                "|---|---|" + "---|" * (len({label(r) for r in subset}) + 1),
            ]
            labels = sorted({label(r) for r in subset})
            nominal = [
                r for r in subset if all(r[a] == NOMINAL[a] for a in varying if NOMINAL.get(a) in varying[a])
            ]
            for scenario, fault in scen_keys:
                cells, means = [], {}
                for name in labels:
                    group = [
                        r
                        for r in nominal
                        if r["scenario"] == scenario and r["fault"] == fault and label(r) == name
                    ]
                    s = _stats(group, metric)
                    means[name] = s["mean"]
                    cells.append(f"{_fmt(s['mean'])} ± {_fmt(s['sd'], 2)} ({_kept(group):.0%})")
                best = {n: m for n, m in means.items() if not math.isnan(m)}
                winner = min(best, key=best.__getitem__) if best else "-"
                lines.append(f"| {scenario} | {fault} | " + " | ".join(cells) + f" | **{winner}** |")
            lines.append("")
            if any(NOMINAL.get(a) in v for a, v in varying.items()):
                lines += [
                    "(This table keeps the nominal point of the varying axes: scales 1, no delay, jitter "
                    "or netem options.)",
                    "",
                ]
            path = out / f"{sweep.name}_errors.png"
            _points_figure(subset, scen_keys, labels, metric, path)
            lines += [f"![{sweep.name} errors]({path.name})", ""]
            figures += 1
        for axis, values in varying.items():
            lines += [
                f"### Share of runs keeping the bound against {AXIS_LABEL.get(axis, f'`{axis}`')}",
                "",
                "| controller | " + " | ".join(_fmt(v) for v in values) + " |",
                "|---|" + "---|" * len(values),
            ]
            for (name,), group in sorted(_group(subset, "label").items()):
                shares = [_kept([r for r in group if r[axis] == v]) for v in values]
                lines.append(f"| {name} | " + " | ".join(f"{c:.0%}" for c in shares) + " |")
            lines.append("")
            path = out / f"{sweep.name}_{axis}.png"
            _line_figure(subset, axis, values, path)
            lines += [f"![kept vs {axis}]({path.name})", ""]
            figures += 1
        if "fault_scale" in varying and "delay_ms" in varying:
            path = out / f"{sweep.name}_fault_delay.png"
            _heat_figure(subset, varying["fault_scale"], varying["delay_ms"], path)
            lines += [
                "### Share keeping the bound over fault scale x delay",
                "",
                f"![fault x delay]({path.name})",
                "",
            ]
            figures += 1
    text = "\n".join(lines) + "\n"
    (out / "report.md").write_text(text)
    return out / "report.md"


def _plt() -> ModuleType:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _points_figure(
    rows: list[dict], scen_keys: list[tuple[str, str]], labels: list[str], metric: str, path: Path
) -> None:
    """Every run's error as a point (one colour per controller), its median as a bar."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(8, 0.45 * len(scen_keys) * len(labels)), 4.8))
    width = 0.8 / len(labels)
    rng = np.random.default_rng(0)  # horizontal spread of the points only
    plotted = False
    for k, name in enumerate(labels):
        color = plt.cm.tab10(k % 10)
        for i, (scenario, fault) in enumerate(scen_keys):
            errors = [
                _number(r[metric])
                for r in rows
                if r["scenario"] == scenario and r["fault"] == fault and label(r) == name
            ]
            values = np.array([max(v, 1e-9) for v in errors if math.isfinite(v)])
            if values.size == 0:
                continue
            plotted = True
            x = i + (k - (len(labels) - 1) / 2) * width
            ax.scatter(x + rng.uniform(-0.3, 0.3, values.size) * width, values, s=9, color=color, alpha=0.6)
            ax.plot([x - 0.4 * width, x + 0.4 * width], [np.median(values)] * 2, color=color, lw=2.5)
        ax.plot([], [], "o", color=color, label=name)
    ax.set_xticks(range(len(scen_keys)))
    ax.set_xticklabels([s if f == "scenario" else f"{s}\n{f}" for s, f in scen_keys], fontsize=8)
    if plotted:
        ax.set_yscale("log")
    else:  # e.g. an RMS after Tf of runs shorter than Tf: nothing to draw on a log axis
        ax.text(0.5, 0.5, f"no finite {metric} in any run", ha="center", transform=ax.transAxes)
    ax.set_ylabel(f"{metric} (every run; bar: median)")
    ax.grid(alpha=0.3, which="both", axis="y")
    ax.legend(fontsize=7, ncol=4, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _line_figure(rows: list[dict], axis: str, values: list[Any], path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    text = any(isinstance(v, str) for v in values)  # categories, in the spec's order
    x = list(range(len(values))) if text else values
    groups = sorted(_group(rows, "label").items())
    for k, ((name,), group) in enumerate(groups):
        kept = [_kept([r for r in group if r[axis] == v]) for v in values]
        if text:  # no lines between categories; side by side, so that equal shares stay visible
            shift = 0.5 * (k - (len(groups) - 1) / 2) / max(1, len(groups))
            ax.plot([p + shift for p in x], kept, "o", color=plt.cm.tab10(k % 10), label=name)
        else:
            ax.plot(x, kept, "-o", color=plt.cm.tab10(k % 10), label=name)
    if text:
        ax.set_xticks(x, [str(v) for v in values], rotation=20, ha="right", fontsize=7)
    ax.set(xlabel=AXIS_LABEL.get(axis, axis), ylabel="share of runs keeping the bound", ylim=(-0.05, 1.05))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _heat_figure(rows: list[dict], scales: list[float], delays: list[float], path: Path) -> None:
    plt = _plt()
    groups = sorted(_group(rows, "label").items())
    fig, axes = plt.subplots(1, len(groups), figsize=(3.2 * len(groups) + 1, 3.4), squeeze=False)
    image = None
    for ax, ((name,), group) in zip(axes[0], groups, strict=True):
        grid = np.array(
            [
                [_kept([r for r in group if r["fault_scale"] == s and r["delay_ms"] == d]) for d in delays]
                for s in scales
            ]
        )
        image = ax.imshow(grid, origin="lower", vmin=0, vmax=1, cmap="RdYlGn", aspect="auto")
        ax.set_xticks(range(len(delays)))
        ax.set_xticklabels([_fmt(d) for d in delays], fontsize=7)
        ax.set_yticks(range(len(scales)))
        ax.set_yticklabels([_fmt(s) for s in scales], fontsize=7)
        ax.set(title=name, xlabel="delay (ms)")
    axes[0][0].set_ylabel("fault scale")
    fig.colorbar(image, ax=axes[0].tolist(), shrink=0.8, label="share keeping the bound")
    fig.savefig(path, dpi=100)
    plt.close(fig)
