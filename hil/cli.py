"""The `hil` command."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hil.config import ConfigError


def _cmd_sim(args: argparse.Namespace) -> int:
    from hil.metrics import compute_metrics
    from hil.scenario import cases, load_scenario
    from hil.simulator import simulate

    scenario = load_scenario(args.scenario)
    if args.duration:
        scenario = scenario.with_duration(args.duration)
    if args.seed is not None:
        scenario = scenario.with_seed(args.seed)
    selected = [
        (c, o)
        for c, o in cases(scenario)
        if (args.controller is None or c == args.controller)
        and (args.smdo is None or o == (args.smdo == "on"))
    ]
    if not selected:
        print(f"error: no case of {args.scenario} matches the filters", file=sys.stderr)
        return 2
    metrics = [compute_metrics(scenario, simulate(scenario, c, o)) for c, o in selected]
    if args.json:
        print(json.dumps(metrics, indent=2))
        return 0
    keys = (
        "peak_error_rad",
        "peak_error_after_onset_rad",
        "rms_error_after_tf_rad",
        "final_error_rad",
        "settling_time_s",
        "time_outside_bound_s",
        "breach_steps",
        "fault_estimate_relative_error",
    )
    print(
        f"{scenario.scenario.title}  ({scenario.scenario.duration_s:g} s, h = {scenario.scenario.step_s:g} s)"
    )
    for m in metrics:
        label = m["controller"] + (" + SMDO" if m["smdo"] else "")
        print(f"  {label}")
        for k in keys:
            v = m[k]
            print(f"    {k:32s} {v:.4g}" if isinstance(v, float) else f"    {k:32s} {v}")
    return 0


def _cmd_paper(args: argparse.Namespace) -> int:
    from hil.paper import run_paper

    out = Path(args.out)
    print(f"hil paper: running the paper's experiments{' (quick)' if args.quick else ''} -> {out}/")
    summary = run_paper(out, quick=args.quick, jobs=args.jobs)
    claims = summary["claims"]
    for c in claims:
        verdict = {True: "reproduced", False: "NOT reproduced", None: "not run"}[c["reproduced"]]
        print(f"  {c['id']:28s} {verdict}")
    ok = sum(1 for c in claims if c["reproduced"])
    print(f"{ok} of {len(claims)} claims reproduce; {summary['wall_time_s']:.0f} s.")
    print(f"report: {out / 'report.md'}   summary: {out / 'summary.json'}")
    return 0


def _cmd_scenarios(args: argparse.Namespace) -> int:
    from hil.scenario import available_scenarios, load_scenario

    for name in available_scenarios():
        s = load_scenario(name).scenario
        print(f"{name:22s} {s.experiment:6s} {s.title}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hil", description="parafoil-hil: FPBSMC + SMDO testbench")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("sim", help="run one scenario in-process and print its metrics")
    p.add_argument("scenario", help="scenario name (see `hil scenarios`) or path to a .toml file")
    p.add_argument("--controller", choices=["fpbsmc", "smc", "bsmc", "pbc"])
    p.add_argument("--smdo", choices=["on", "off"])
    p.add_argument("--duration", type=float, help="override the duration (s)")
    p.add_argument("--seed", type=int, help="override the noise seed")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.set_defaults(func=_cmd_sim)

    p = sub.add_parser("paper", help="run every experiment, write report.md, summary.json and figures")
    p.add_argument("--out", default="logs/paper", help="output directory (default logs/paper)")
    p.add_argument("--quick", action="store_true", help="shorter runs (each scenario's quick_duration_s)")
    p.add_argument("--jobs", type=int, help="worker processes (default: one per core)")
    p.set_defaults(func=_cmd_paper)

    p = sub.add_parser("scenarios", help="list the scenarios")
    p.set_defaults(func=_cmd_scenarios)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
