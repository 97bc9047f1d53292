"""The `hil` command.

Every bad configuration or command line ends here as one line on stderr and exit 2
(:data:`hil.realtime.health.EXIT_USAGE`), before anything starts: argparse's own errors (the
validators of :mod:`hil.realtime.options`, through :class:`hil.realtime.options.Parser`), a
:class:`~hil.config.loading.ConfigError` (``hil CMD: FILE: field 'F': reason``) and an
:class:`~hil.config.loading.OptionError` (``hil CMD: --OPTION: reason``).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from pathlib import Path

from hil.config.loading import ConfigError, OptionError
from hil.realtime.health import EXIT_LOOP_FAILED


def _with_duration(scenario, duration_s: float | None):
    """``scenario`` for ``--duration`` (when given); a duration that is no run names the option."""
    from hil.config.scenario import step_count_problem

    if not duration_s:
        return scenario
    problem = step_count_problem(duration_s, scenario.scenario.step_s)
    if problem:
        raise OptionError("--duration", problem)
    return scenario.with_duration(duration_s)


def _cmd_sim(args: argparse.Namespace) -> int:
    from hil.config.controllers import resolve_controller
    from hil.config.scenario import cases, load_scenario
    from hil.core.controllers.base import LawFailure
    from hil.sim.metrics import compute_metrics
    from hil.sim.simulator import simulate

    scenario = _with_duration(load_scenario(args.scenario), args.duration)
    if args.seed is not None:
        scenario = scenario.with_seed(args.seed)
    from hil.realtime.options import actuation_scenario

    scenario = actuation_scenario(scenario, args.actuation)  # as hil run --actuation does
    every = cases(scenario)
    if args.controller is not None:  # the scenario's cases of that law; any other law in their place
        resolve_controller(args.controller, scenario.controller)
        if not any(c == args.controller for c, _ in every):
            every = [(args.controller, o) for o in scenario.scenario.observer]
    selected = [
        (c, o)
        for c, o in every
        if (args.controller is None or c == args.controller)
        and (args.smdo is None or o == (args.smdo == "on"))
    ]
    if not selected:
        print(f"error: no case of {args.scenario} matches the filters", file=sys.stderr)
        return 2
    try:
        metrics = [compute_metrics(scenario, simulate(scenario, c, o)) for c, o in selected]
    except LawFailure as exc:
        print(f"hil sim: the control law failed ({exc.kind}): {exc}", file=sys.stderr)
        return EXIT_LOOP_FAILED
    lost = [m for m in metrics if not m["finite"]]
    for m in lost:  # a diverged run is the loop's failure, whatever its numbers
        at = m["diverged_at_s"]
        when = f"at {at:.4g} s" if at is not None else "(a non-finite value)"
        label = m["controller"] + (" + SMDO" if m["smdo"] else "")
        print(f"hil sim: {label} diverged {when}: its error metrics are inf", file=sys.stderr)
    code = EXIT_LOOP_FAILED if lost else 0
    if args.json:
        print(json.dumps(metrics, indent=2))
        return code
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
    return code


ACTUATION_ORDER = ("ideal", "limited", "brakes")


def _cmd_paper(args: argparse.Namespace) -> int:
    from hil.studies.paper import run_paper

    out = Path(args.out)
    print(f"hil paper: running the paper's experiments{' (quick)' if args.quick else ''} -> {out}/")
    summary = run_paper(out, quick=args.quick, jobs=args.jobs, actuations=args.actuation or ACTUATION_ORDER)
    claims = summary["claims"]
    for c in claims:
        verdict = {True: "reproduced", False: "NOT reproduced", None: "not run"}[c["reproduced"]]
        print(f"  {c['id']:28s} {verdict}")
    ok = sum(1 for c in claims if c["reproduced"])
    print(f"{ok} of {len(claims)} claims reproduce; {summary['wall_time_s']:.0f} s.")
    print(f"report: {out / 'report.md'}   summary: {out / 'summary.json'}")
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from hil.core.controllers.base import LawFailure
    from hil.studies.compare import compare

    out = Path(args.out)
    print(
        f"hil compare: {args.controller} against {args.against}{' (quick)' if args.quick else ''} -> {out}/"
    )
    try:
        summary = compare(
            args.controller, args.against, out, quick=args.quick, jobs=args.jobs, parameters=args.parameters
        )
    except LawFailure as exc:
        print(f"hil compare: the control law failed ({exc.kind}): {exc}", file=sys.stderr)
        return EXIT_LOOP_FAILED
    for law in (args.against, args.controller):
        claims = summary["claims"][law]
        held = sum(1 for c in claims if c["reproduced"])
        print(f"  {law}: {held} of {len(claims)} of the paper's claims about FPBSMC hold in its place")
    print(f"{summary['wall_time_s']:.0f} s; report: {out / 'compare.md'}   summary: {out / 'compare.json'}")
    for r in summary["lost_runs"]:  # a diverged run of a compared law is the loop's failure, as in hil sim
        at, failure = r["diverged_at_s"], r.get("law_failure")
        when = f"diverged at {at:.4g} s" if at is not None else "diverged (a non-finite value)"
        if failure:
            when = f"failed ({failure['kind']}): {failure['message']}"
        label = f"{r['controller']}{' + SMDO' if r['smdo'] else ''} on {r['scenario']}"
        print(f"hil compare: {label} {when}: its error metrics are inf", file=sys.stderr)
    return EXIT_LOOP_FAILED if summary["lost_runs"] else 0


def _cmd_claim_map(args: argparse.Namespace) -> int:
    from hil.studies.claim_map import load_claim_map, run_claim_map, summary_line

    spec = load_claim_map(args.spec)
    out = Path(args.out or f"logs/claim_maps/{spec.claim_map.name}")
    print(f"hil claim-map: {spec.claim_map.title} -> {out}/")
    result = run_claim_map(spec, out, log=print if args.verbose else (lambda *_: None))
    print(summary_line(result))
    print(f"report: {out / 'report.md'}")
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
    b = report["brakes"]
    print(
        f"  brakes at trim: q S b {b['q_S_b_Nm']:.3g} N m; q S b Cnda {b['q_S_b_Cnda_Nm']:.3g} N m "
        f"(canopy axes); one brake fully down, body axes: yaw {b['effectiveness_Nm'][2][1]:.3g}, "
        f"roll {b['effectiveness_Nm'][0][1]:.3g} N m"
    )
    if "yaw_torque_limit_Nm" in b:
        print(
            f"  limited actuation's defaults: {b['yaw_torque_limit_Nm']:.3g} N m, "
            f"{b['yaw_torque_rate_Nm_s']:.3g} N m/s (both brakes reversing at full speed)"
        )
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

    scenario = _with_duration(load_scenario(args.scenario), args.duration)
    comparison = compare_models(scenario)
    numbers = comparison["numbers"]
    if args.plot:
        model_check_figure(scenario, comparison, Path(args.plot))
    print(json.dumps(numbers, indent=2))
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from hil.bench.options import BenchOptions

    options = BenchOptions.from_args(args)
    _check_run(options)  # every usage error before the run directory, a viewer or a process exists
    if options.controller is not None:  # a user's law is checked here, before any process starts
        from hil.config.controllers import resolve_controller
        from hil.config.scenario import load_scenario

        resolve_controller(options.controller, load_scenario(options.scenario).controller)
    web = None
    if args.record and args.rerun.startswith("serve-web"):
        # the web viewer is this command's, not the recorder's: it keeps the run until Ctrl-C
        from hil.io.viewer import WebViewer

        web = WebViewer.start(host=args.rerun.partition("=")[2] or "127.0.0.1")
        args.rerun = f"connect={web.grpc_url}"
        options = BenchOptions.from_args(args)
        print(f"hil run: web viewer on {web.url}")
    if args.record and args.foxglove:
        from hil.io.foxglove_live import LAYOUT

        print(f"hil run: Foxglove live view on ws://{args.foxglove} (layout {LAYOUT})")
    try:
        return _run_and_report(options, args, web)
    finally:
        if web is not None:
            web.stop()


def _run_and_report(options, args: argparse.Namespace, web) -> int:
    from hil.bench.launcher import RunFailed, RunRefused, run_bench
    from hil.bench.options import BenchError
    from hil.bench.summary import print_summary
    from hil.realtime import health

    failure: RunFailed | None = None
    try:
        summary = run_bench(options)
    except RunFailed as exc:  # the run happened: its summary, then why it failed
        summary, failure = exc.summary, exc
    except RunRefused as exc:  # before anything started
        print(f"hil run: {exc}", file=sys.stderr)
        return health.EXIT_USAGE
    except BenchError as exc:
        print(f"hil run failed: {exc}", file=sys.stderr)
        return 1
    print_summary(summary)
    for error in summary.get("write_errors") or []:
        print(f"hil run: {error}", file=sys.stderr)
    if args.summary:
        Path(args.summary).write_text(json.dumps(summary, indent=2, default=float))
        print(f"summary: {args.summary}")
    if web is not None:
        _serve_until_interrupted(web.url)
    if failure is not None:
        print(f"hil run failed: {failure}", file=sys.stderr)
        return failure.exit_code
    return health.exit_code(summary["verdict"])


def _run_epilog() -> str:
    from hil.realtime import health

    codes = "\n".join(f"  {code}  {text}" for code, text in sorted(health.EXIT_MEANINGS.items()))
    return (
        "The summary's first line is the verdict: healthy, degraded (the loop closed, but not at every "
        "step)\nor failed, with its reasons (docs/integrity.md).\n\nexit codes:\n" + codes
    )


_RUN_EPILOG = _run_epilog()


def _check_run(options) -> None:
    """What ``hil run`` refuses before it writes a run directory or starts a process: the scenario
    and its step count at ``--rate`` and ``--duration``, the netem links, the time scale, the
    vehicle file and where the run directory goes (the options' own validators ran already)."""
    from hil.bench.options import BenchError
    from hil.config.scenario import load_scenario, step_count_problem

    scenario = load_scenario(options.scenario)
    step_s = 1.0 / options.rate if options.rate else scenario.scenario.step_s
    problem = step_count_problem(options.duration or scenario.scenario.duration_s, step_s)
    if problem:
        given = [
            flag for flag, value in (("--rate", options.rate), ("--duration", options.duration)) if value
        ]
        raise OptionError(" and ".join(given), problem)  # a scenario's own figures were checked when loaded
    try:
        options.netem_specs()
        options.check_time_scale(step_s)
    except BenchError as exc:
        raise OptionError(str(exc).split(" ")[0], str(exc)) from None  # each names its option first
    if options.backend == "mavlink":
        from hil.config.vehicle import load_vehicle

        load_vehicle(options.vehicle)


def _check_sink(flag: str, mode: str) -> None:
    from hil.realtime.options import sink_problem

    problem = sink_problem(mode)
    if problem:
        raise OptionError(flag, problem)


def _serve_until_interrupted(url: str) -> None:
    import time

    print(f"serving on {url}; Ctrl-C to stop", flush=True)
    try:
        while True:
            time.sleep(1)
    except KeyboardInterrupt:
        pass


def _cmd_replay(args: argparse.Namespace) -> int:
    from hil.io.logfiles import replay

    if args.connect:  # no viewer listening: refused before anything is read
        _check_sink("--connect", "connect" if args.connect is True else f"connect={args.connect}")
    mode = "auto"
    if args.save:
        mode = f"save={args.save}"
    elif args.serve_web:
        mode = f"serve-web={args.serve_web}"
    elif args.connect:
        mode = "connect" if args.connect is True else f"connect={args.connect}"
    result = replay(Path(args.mcap), mode, speed=args.speed, scalar_hz=args.rerun_hz)
    web = result["web"]
    if web is not None:
        try:
            _serve_until_interrupted(web.url)
        finally:
            web.stop()
    return 0


def _cmd_recover(args: argparse.Namespace) -> int:
    from hil.io.logfiles import recover

    if args.out and Path(args.out).resolve() == Path(args.mcap).resolve():
        raise OptionError(
            "--out", f"{args.out} is the input file; the recovered copy needs a name of its own"
        )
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
    from tqdm import tqdm

    from hil.config.controllers import resolve_controller
    from hil.config.scenario import load_scenario

    base = _with_duration(load_scenario(args.scenario), args.duration)  # before the bar and any output
    for name in args.controllers:  # a user's law imports and its parameters check
        resolve_controller(name, base.controller, "--controllers")
    out = Path(args.out)
    print(f"hil latency-study: {args.scenario} -> {out}/")
    bar = tqdm(unit="step", desc="latency-study", disable=args.no_progress, smoothing=0.1)

    def progress(done: int, steps: int) -> None:  # the batch's steps, as `hil campaign` shows its runs
        bar.total = steps
        bar.update(done - bar.n)

    try:
        study(
            args.scenario, out, tuple(args.delays), args.jitter_fraction, tuple(args.controllers),
            args.duration, args.seed, netem=args.netem, progress=progress,
        )  # fmt: skip
    finally:
        bar.close()
    print(f"report: {out / 'report.md'}")
    return 0


def _cmd_campaign(args: argparse.Namespace) -> int:
    from hil.studies.campaign import CampaignFailed, CampaignInterrupted, load_spec, run_campaign
    from hil.studies.cluster import SchedulerUnreachable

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
    except SchedulerUnreachable as exc:
        print(f"hil campaign: --scheduler: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"error: cannot write the campaign's output in {out}: {exc}", file=sys.stderr)
        return 2
    return 0


def build_parser() -> argparse.ArgumentParser:
    from hil.bench.options import add_run_arguments
    from hil.realtime import options as checks  # the argparse types, defined once
    from hil.realtime.options import CONTROLLER_NAMES, SMDO_SETTINGS

    parser = checks.Parser(prog="hil", description="parafoil-hil: FPBSMC + SMDO testbench")
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("sim", help="run one scenario in-process and print its metrics")
    p.add_argument("scenario", help="scenario name (see `hil scenarios`) or path to a .toml file")
    p.add_argument(
        "--controller",
        help="only this controller's cases: fpbsmc, smc, bsmc, pbc, package.module:ClassName, a registered "
        "name, or the scenario's [controller] name (a law the scenario does not list runs in its place)",
    )
    p.add_argument("--smdo", choices=SMDO_SETTINGS, help="only the cases with (on) or without (off) the SMDO")
    p.add_argument("--duration", type=checks.SECONDS, help="override the duration (s)")
    p.add_argument("--seed", type=checks.NON_NEGATIVE_INT, help="override the noise seed")
    p.add_argument(
        "--actuation",
        choices=ACTUATION_ORDER,
        help="what the command becomes before the plant (default: the scenario's [actuator]), as "
        "`hil run --actuation`",
    )
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.set_defaults(func=_cmd_sim)

    p = sub.add_parser("paper", help="run every experiment, write report.md, summary.json and figures")
    p.add_argument("--out", type=checks.output_dir, default="logs/paper", help="output directory")
    p.add_argument("--quick", action="store_true", help="shorter runs (each scenario's quick_duration_s)")
    p.add_argument("--jobs", type=checks.COUNT, help="worker processes (default: one per core)")
    p.add_argument(
        "--actuation",
        action="append",
        choices=ACTUATION_ORDER,
        help="decide the claims under this actuation (repeat for several; the first is the main runs'; "
        "default: ideal, limited and brakes)",
    )
    p.set_defaults(func=_cmd_paper)

    p = sub.add_parser(
        "compare",
        help="a user's law beside a paper's law on IV-B1..IV-B3, with the claims' rules",
    )
    p.add_argument(
        "--controller",
        required=True,
        help="the law to test: package.module:ClassName, file.py:ClassName or a registered name",
    )
    p.add_argument("--against", default="fpbsmc", help="the law to compare with (default fpbsmc)")
    p.add_argument(
        "--parameters",
        help="a TOML file (a scenario) whose [controller] table gives the law's parameters",
    )
    p.add_argument("--out", default="logs/compare", help="output directory (default logs/compare)")
    p.add_argument("--quick", action="store_true", help="shorter runs (each scenario's quick_duration_s)")
    p.add_argument("--jobs", type=checks.COUNT, help="worker processes (default: one per core)")
    p.set_defaults(func=_cmd_compare)
    p = sub.add_parser("claim-map", help="every claim of the paper decided over a grid of settings")
    p.add_argument("spec", help="claim map name (hil/campaigns/NAME.toml) or path to a .toml file")
    p.add_argument("--out", help="output directory (default logs/claim_maps/NAME)")
    p.add_argument("--verbose", action="store_true", help="print every grid point")
    p.set_defaults(func=_cmd_claim_map)

    p = sub.add_parser("model", help="the 9-DOF model: trim check, comparison with the second-order model")
    model_sub = p.add_subparsers(dest="model_command", required=True)
    q = model_sub.add_parser(
        "check", help="steady glide and turns of the 9-DOF model, with the analytic glide"
    )
    q.add_argument("--params", default="heavy", help="parameter set name (hil/params) or .toml path")
    q.add_argument(
        "--panels",
        type=checks.number(0, 200, integer=True),
        help="multi-panel aerodynamics with N panels, 0 for a single point (default: the set's)",
    )
    q.add_argument(
        "--brakes",
        type=checks.number(0, 1),
        nargs="+",
        default=[0.1, 0.25, 0.5],
        help="right-brake settings (0 to 1)",
    )
    q.add_argument("--json", action="store_true", help="print JSON")
    q.set_defaults(func=_cmd_model_check)
    q = model_sub.add_parser("compare", help="IV-A1 (Fig. 5): 9-DOF vs second-order yaw, same inputs")
    q.add_argument("scenario", nargs="?", default="iv_a1_model_check", help="scenario name or .toml path")
    q.add_argument("--duration", type=checks.SECONDS, help="override the scenario's duration (s)")
    q.add_argument("--plot", type=checks.output_file, help="write the figure to this PNG")
    q.set_defaults(func=_cmd_model_compare)

    p = sub.add_parser(
        "run",
        help="the real-time UDP bench: plant server, controller client, servo bridge",
        epilog=_RUN_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_run_arguments(p)  # its own, and the processes' options it forwards (hil.realtime.options)
    p.add_argument("--summary", type=checks.output_file, help="also write the summary JSON here")
    p.set_defaults(func=_cmd_run)
    for name, (_, text) in PASS_THROUGH.items():  # listed for `hil --help`; main() hands them over
        if name != "record":  # listed after replay and recover, below
            sub.add_parser(name, help=text, add_help=False)

    p = sub.add_parser("replay", help="replay a run's MCAP in Rerun, with the live blueprint")
    p.add_argument("mcap", type=checks.mcap_file, help="the run's MCAP file")
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--save",
        type=checks.output_file,
        help="write an .rrd here (default: a viewer if one listens, else NAME.replay.rrd)",
    )
    g.add_argument(
        "--serve-web",
        nargs="?",
        const="127.0.0.1",
        metavar="HOST",
        help="serve a web viewer (port 9090, gRPC 9876, or free ones) on HOST (default 127.0.0.1) "
        "until Ctrl-C; prints its URL",
    )
    g.add_argument(
        "--connect",
        nargs="?",
        const=True,
        metavar="URL",
        help="stream to a viewer (default port 9876, or URL)",
    )
    p.add_argument(
        "--speed", type=checks.NON_NEGATIVE, default=0.0, help="1 = as recorded, 0 = as fast as possible"
    )
    p.add_argument("--rerun-hz", type=checks.POSITIVE, default=100.0, help="plot rate (as the live view)")
    p.set_defaults(func=_cmd_replay)
    p = sub.add_parser("recover", help="write a finished copy of an MCAP cut off by a crash")
    p.add_argument("mcap", type=checks.mcap_file, help="the MCAP file that was cut off")
    p.add_argument(
        "--out", type=checks.output_file, help="where the copy goes (default: NAME.recovered.mcap beside it)"
    )
    p.set_defaults(func=_cmd_recover)
    sub.add_parser("record", help=PASS_THROUGH["record"][1], add_help=False)

    p = sub.add_parser("latency-study", help="sweep command-link delay and jitter for the controllers")
    p.add_argument("--scenario", default="iv_b2_fault_c", help="scenario name or .toml path")
    p.add_argument("--out", type=checks.output_dir, default="logs/latency", help="output directory")
    p.add_argument(
        "--delays",
        type=checks.number(0, 10_000),
        nargs="+",
        default=[0, 2, 5, 10, 20, 50],
        help="command-link delays (ms)",
    )
    p.add_argument(
        "--jitter-fraction",
        type=checks.NON_NEGATIVE,
        default=0.25,
        help="jitter as a fraction of the delay (0: none)",
    )
    p.add_argument(
        "--controllers",
        nargs="+",
        default=["fpbsmc", "bsmc", "pbc"],
        help="the laws: the paper's (" + ", ".join(CONTROLLER_NAMES) + ") or a user's (docs/controllers.md)",
    )
    p.add_argument("--duration", type=checks.SECONDS, help="override the scenario's duration (s)")
    p.add_argument("--seed", type=checks.NON_NEGATIVE_INT, default=1, help="seed of the link's delay draws")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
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
    p.add_argument(
        "--out",
        type=checks.output_dir,
        required=True,
        help="output directory (run again with the same one to resume)",
    )
    p.add_argument(
        "--scheduler",
        type=checks.scheduler_address,
        help="address of an existing Dask scheduler, tcp://HOST:PORT (default: a LocalCluster)",
    )
    p.add_argument(
        "--workers", type=checks.COUNT, help="LocalCluster workers (default: the spec's, else one per CPU)"
    )
    p.add_argument(
        "--batch-size",
        type=checks.COUNT,
        help="runs per batch (default: the spec's, else sized to the workers)",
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


def _version() -> str:
    """The installed package's version (its metadata), else the one ``pyproject.toml`` gives."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("parafoil-hil")
    except PackageNotFoundError:  # run from a source tree that was never installed
        import tomllib

        return tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"]["version"]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    prog = f"hil {argv[0]}" if argv and not argv[0].startswith("-") else "hil"
    import signal

    from hil.core.controllers.base import on_sigint

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, on_sigint)  # a Ctrl-C, told from a user's law's own KeyboardInterrupt
    try:
        if argv and argv[0] in PASS_THROUGH:
            import importlib

            return importlib.import_module(PASS_THROUGH[argv[0]][0]).main(argv[1:])
        args = build_parser().parse_args(argv)
        return args.func(args)
    except SystemExit as exc:  # argparse: --help and --version (0), a usage error (2), already printed
        if exc.code is None or isinstance(exc.code, int):
            return exc.code or 0
        print(exc.code, file=sys.stderr)
        return 1
    except (ConfigError, OptionError) as exc:  # one line, exit 2 (health.EXIT_USAGE), nothing started
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # a Ctrl-C: one line, the shell's code for SIGINT
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `hil scenarios | head`: the reader left; no traceback (Python docs' recipe)
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    sys.exit(main())
