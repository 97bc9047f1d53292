"""The `hil` command."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hil.config.loading import ConfigError


def _cmd_sim(args: argparse.Namespace) -> int:
    from hil.config.scenario import cases, load_scenario
    from hil.sim.metrics import compute_metrics
    from hil.sim.simulator import simulate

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
    from hil.studies.paper import run_paper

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
    from hil.config.scenario import available_scenarios, load_scenario

    for name in available_scenarios():
        s = load_scenario(name).scenario
        print(f"{name:22s} {s.experiment:6s} {s.title}")
    return 0


def _cmd_model_check(args: argparse.Namespace) -> int:
    from hil.studies.model_check import trim_report

    report = trim_report(args.params, args.panels, tuple(args.brakes))
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    g = report["glide"]
    aero = f"{report['panels']} panels" if report["panels"] else "single point"
    print(f"9-DOF trim of parameter set {args.params!r} ({aero})")
    print(f"  {'':24s} {'simulated':>10s} {'analytic':>10s}")
    print(f"  {'airspeed (m/s)':24s} {g['airspeed_m_s']:10.3f} {g['analytic_airspeed_m_s']:10.3f}")
    print(f"  {'sink rate (m/s)':24s} {g['sink_rate_m_s']:10.3f} {g['analytic_sink_rate_m_s']:10.3f}")
    print(f"  {'glide ratio':24s} {g['glide_ratio']:10.3f} {g['analytic_glide_ratio']:10.3f}")
    print(f"  {'angle of attack (deg)':24s} {g['alpha_canopy_deg']:10.3f}")
    print(f"  {'relative yaw (deg)':24s} {g['relative_yaw_deg']:10.3f}")
    print(f"  residual |dv/dt|, |dw/dt| at trim: {report['glide_residual']:.2e}")
    print("  steady right turns: brake  turn rate (deg/s)  g tan(phi)/V (deg/s)  substage roll (deg)")
    for t in report["turns"]:
        print(
            f"    {t['right_brake']:22.2f} {t['turn_rate_deg_s']:18.3f}"
            f" {t['coordinated_turn_rate_deg_s']:21.3f}"
            f" {t['roll_substage_deg']:20.2f}"
        )
    return 0


def _cmd_model_compare(args: argparse.Namespace) -> int:
    from hil.config.scenario import load_scenario
    from hil.studies.model_check import compare_models, model_check_figure

    scenario = load_scenario(args.scenario)
    if args.duration:
        scenario = scenario.with_duration(args.duration)
    comparison = compare_models(scenario)
    numbers = comparison["numbers"]
    if args.plot:
        model_check_figure(scenario, comparison, Path(args.plot))
    print(json.dumps(numbers, indent=2))
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from hil.bench.launcher import run_bench
    from hil.bench.options import BenchError, BenchOptions
    from hil.bench.summary import print_summary

    options = BenchOptions.from_args(args)
    try:
        summary = run_bench(options)
    except BenchError as exc:
        print(f"hil run failed: {exc}", file=sys.stderr)
        return 1
    print_summary(summary)
    if args.summary:
        Path(args.summary).write_text(json.dumps(summary, indent=2, default=float))
        print(f"summary: {args.summary}")
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from hil.io.logfiles import replay

    mode = "auto"
    if args.save:
        mode = f"save={args.save}"
    elif args.serve_web:
        mode = "serve-web"
    elif args.connect:
        mode = "connect" if args.connect is True else f"connect={args.connect}"
    replay(Path(args.mcap), mode, speed=args.speed, scalar_hz=args.rerun_hz)
    if args.serve_web:
        print("serving; Ctrl-C to stop")
        try:
            while True:
                import time

                time.sleep(1)
        except KeyboardInterrupt:
            pass
    return 0


def _cmd_recover(args: argparse.Namespace) -> int:
    from hil.io.logfiles import recover

    recover(Path(args.mcap), Path(args.out) if args.out else None)
    return 0


def _cmd_latency_study(args: argparse.Namespace) -> int:
    from hil.core.netem import NetemError
    from hil.sim.link import command_link_text
    from hil.studies.latency import study

    try:
        command_link_text(1.0, 0.0, args.netem)  # checked before anything runs
    except NetemError as exc:
        print(f"hil latency-study: --netem: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    print(f"hil latency-study: {args.scenario} -> {out}/")
    study(
        args.scenario, out, tuple(args.delays), args.jitter_fraction, tuple(args.controllers),
        args.duration, args.seed, netem=args.netem,
    )  # fmt: skip
    print(f"report: {out / 'report.md'}")
    return 0


def _cmd_campaign(args: argparse.Namespace) -> int:
    from hil.studies.campaign import CampaignFailed, CampaignInterrupted, load_spec, run_campaign

    spec = load_spec(args.spec)
    out = Path(args.out)
    if args.dry_run:
        from hil.studies.campaign import describe_plan

        print(describe_plan(spec, out, args.workers, args.batch_size))
        return 0
    try:
        run_campaign(
            spec,
            out,
            scheduler=args.scheduler,
            workers=args.workers,
            batch_size=args.batch_size,
            progress=not args.no_progress,
        )
    except CampaignInterrupted:
        return 130
    except CampaignFailed as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"error: cannot write the campaign's output in {out}: {exc}", file=sys.stderr)
        return 2
    return 0


def build_parser() -> argparse.ArgumentParser:
    from hil.bench.options import add_run_arguments
    from hil.realtime.options import CONTROLLER_NAMES, SMDO_SETTINGS

    parser = argparse.ArgumentParser(prog="hil", description="parafoil-hil: FPBSMC + SMDO testbench")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("sim", help="run one scenario in-process and print its metrics")
    p.add_argument("scenario", help="scenario name (see `hil scenarios`) or path to a .toml file")
    p.add_argument("--controller", choices=CONTROLLER_NAMES, help="only this controller's cases")
    p.add_argument("--smdo", choices=SMDO_SETTINGS, help="only the cases with (on) or without (off) the SMDO")
    p.add_argument("--duration", type=float, help="override the duration (s)")
    p.add_argument("--seed", type=int, help="override the noise seed")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.set_defaults(func=_cmd_sim)

    p = sub.add_parser("paper", help="run every experiment, write report.md, summary.json and figures")
    p.add_argument("--out", default="logs/paper", help="output directory (default logs/paper)")
    p.add_argument("--quick", action="store_true", help="shorter runs (each scenario's quick_duration_s)")
    p.add_argument("--jobs", type=int, help="worker processes (default: one per core)")
    p.set_defaults(func=_cmd_paper)

    p = sub.add_parser("model", help="the 9-DOF model: trim check, comparison with the second-order model")
    model_sub = p.add_subparsers(dest="model_command", required=True)
    q = model_sub.add_parser(
        "check", help="steady glide and turns of the 9-DOF model, with the analytic glide"
    )
    q.add_argument("--params", default="heavy", help="parameter set name or .toml path (default heavy)")
    q.add_argument("--panels", type=int, help="multi-panel aerodynamics with N panels (default: the set's)")
    q.add_argument("--brakes", type=float, nargs="+", default=[0.1, 0.25, 0.5], help="right-brake settings")
    q.add_argument("--json", action="store_true", help="print JSON")
    q.set_defaults(func=_cmd_model_check)
    q = model_sub.add_parser("compare", help="IV-A1 (Fig. 5): 9-DOF vs second-order yaw, same inputs")
    q.add_argument("scenario", nargs="?", default="iv_a1_model_check")
    q.add_argument("--duration", type=float)
    q.add_argument("--plot", help="write the figure to this PNG")
    q.set_defaults(func=_cmd_model_compare)

    p = sub.add_parser("run", help="the real-time UDP bench: plant server, controller client, servo bridge")
    add_run_arguments(p)  # its own, and the processes' options it forwards (hil.realtime.options)
    p.add_argument("--summary", help="also write the summary JSON here")
    p.set_defaults(func=_cmd_run)
    for name, (_, text) in PASS_THROUGH.items():  # listed for `hil --help`; main() hands them over
        if name != "record":  # listed after replay and recover, below
            sub.add_parser(name, help=text, add_help=False)

    p = sub.add_parser("replay", help="replay a run's MCAP in Rerun, with the live blueprint")
    p.add_argument("mcap")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--save", help="write an .rrd here")
    g.add_argument("--serve-web", action="store_true", help="serve a web viewer on port 9090")
    g.add_argument("--connect", nargs="?", const=True, help="stream to a viewer (default port 9876, or URL)")
    p.add_argument("--speed", type=float, default=0.0, help="1 = as recorded, 0 = as fast as possible")
    p.add_argument("--rerun-hz", type=float, default=100.0, help="plot rate (as the live view)")
    p.set_defaults(func=_cmd_replay)
    p = sub.add_parser("recover", help="write a finished copy of an MCAP cut off by a crash")
    p.add_argument("mcap")
    p.add_argument("--out", help="default: NAME.recovered.mcap beside it")
    p.set_defaults(func=_cmd_recover)
    sub.add_parser("record", help=PASS_THROUGH["record"][1], add_help=False)

    p = sub.add_parser("latency-study", help="sweep command-link delay and jitter for the controllers")
    p.add_argument("--scenario", default="iv_b2_fault_c")
    p.add_argument("--out", default="logs/latency")
    p.add_argument("--delays", type=float, nargs="+", default=[0, 2, 5, 10, 20, 50], help="ms")
    p.add_argument("--jitter-fraction", type=float, default=0.25, help="jitter as a fraction of the delay")
    p.add_argument("--controllers", nargs="+", default=["fpbsmc", "bsmc", "pbc"])
    p.add_argument("--duration", type=float, help="override the scenario's duration (s)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument(
        "--netem",
        default="",
        help="further netem options on every link, e.g. 'loss 5%%' (no delay of its own)",
    )
    p.set_defaults(func=_cmd_latency_study)

    p = sub.add_parser(
        "campaign", help="fault, latency, parameter and seed sweeps: vectorised batches on Dask (resumable)"
    )
    p.add_argument("spec", help="campaign name (hil/campaigns/NAME.toml) or path to a .toml file")
    p.add_argument("--out", required=True, help="output directory (run again with the same one to resume)")
    p.add_argument("--scheduler", help="address of an existing Dask scheduler (default: a LocalCluster)")
    p.add_argument("--workers", type=int, help="LocalCluster workers (default: the spec's, else one per CPU)")
    p.add_argument(
        "--batch-size", type=int, help="runs per batch (default: the spec's, else sized to the workers)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--dry-run", action="store_true", help="print the plan (sweeps, runs, batches, done) and stop"
    )
    p.set_defaults(func=_cmd_campaign)

    p = sub.add_parser("scenarios", help="list the scenarios")
    p.set_defaults(func=_cmd_scenarios)
    return parser


# Commands that are a process of their own: everything after the name is that process's
# arguments. They are handed over before argparse sees them: a REMAINDER positional does not take
# an option as its first word (`hil plant --help` was refused as "unrecognized arguments").
PASS_THROUGH = {
    "netem": ("netem_proxy.proxy", "a UDP proxy with netem impairment (see `hil netem --help`)"),
    "fake-vehicle": (
        "servo_bridge.fake_vehicle",
        "a MAVLink vehicle stand-in (see `hil fake-vehicle --help`)",
    ),
    "vehicle": (
        "servo_bridge.mavlink_tool",
        "a flight controller against its vehicle file: check, params, setup-signing (`hil vehicle -h`)",
    ),
    "plant": ("plant_server.server", "the plant server alone (see `hil plant --help`)"),
    "controller": ("controller_client.client", "the controller client alone (see `hil controller --help`)"),
    "bridge": ("servo_bridge.bridge", "the servo bridge alone (see `hil bridge --help`)"),
    "record": ("recorder.recorder", "the recorder alone (see `hil record --help`)"),
    "host-check": (
        "host_check.check",
        "how much this machine stalls a 1 kHz loop, before any bench runs (see `hil host-check --help`)",
    ),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in PASS_THROUGH:
        import importlib

        return importlib.import_module(PASS_THROUGH[argv[0]][0]).main(argv[1:])
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `hil scenarios | head`: the reader left; no traceback (Python docs' recipe)
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    sys.exit(main())
