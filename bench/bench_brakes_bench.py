"""Every demo and paper scenario flown by its brakes on the bench (``hil run --actuation brakes``); JSON.

Each scenario's first case (controller, SMDO) runs in lockstep over real UDP with the plant's brake
actuation (:mod:`hil.core.actuation`): the law's torque, after the bridge's servos and faults, is
allocated to the left and right brakes, the winch moves them within its travel and speed, and the
canopy's aerodynamics (9-DOF) or the trim control effectiveness (second order) make the moment; the
law and the SMDO see that applied torque. Per scenario: the verdict, the time outside the bound, the
peak applied torque, the steps on which it fell short of the delivered torque (saturated), the
deflections' range and fastest rate (from ``plant.npz``), and the same scenario in process under
brakes (``Scenario.with_actuation``) for comparison. With ``--realtime``, ``demo_brakes`` also runs in
real time.

Target: every scenario runs to its end (no crashed or failed loop) with brake actuation; its
tracking figures are reported whatever they are. The MAVLink scenario goes through the stand-in
vehicle. Default: each scenario's ``quick_duration_s`` capped at ``--duration`` (1 s), about 2 minutes
on a quiet 2-core machine.

    python bench/bench_brakes_bench.py [--duration 2] [--realtime] [--scenarios a b ...]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hil.bench.launcher import RunFailed, run_bench
from hil.bench.options import BenchOptions
from hil.config.scenario import available_scenarios, cases, load_scenario
from hil.sim.metrics import compute_metrics
from hil.sim.simulator import simulate


def paper_and_demo_scenarios() -> list[str]:
    """Every shipped scenario with a closed loop: the paper's experiments and the demos."""
    return [name for name in available_scenarios() if load_scenario(name).model_check is None]


def bench_case(name: str, duration: float, mode: str, out: Path) -> dict:
    scenario = load_scenario(name)
    duration = min(duration, scenario.scenario.quick_duration_s or scenario.scenario.duration_s)
    backend = "mavlink" if name.startswith("mavlink") else "scenario"
    options = BenchOptions(
        scenario=name, duration=duration, mode=mode, actuation="brakes", backend=backend,
        out=str(out), record=False,
    )  # fmt: skip
    started = time.perf_counter()
    try:
        summary = run_bench(options, log=lambda *_: None)
    except RunFailed as exc:
        summary = exc.summary
    wall = time.perf_counter() - started
    plant = json.loads((out / "plant.json").read_text()) if (out / "plant.json").exists() else {}
    actuation = plant.get("actuation") or {}
    tracking = summary.get("tracking") or {}
    controller, observer = cases(scenario)[0]
    inproc = compute_metrics(
        scenario.with_duration(duration).with_actuation("brakes"),
        simulate(scenario.with_duration(duration).with_actuation("brakes"), controller, observer),
    )
    return {
        "scenario": name,
        "mode": mode,
        "plant_model": summary.get("plant_model"),
        "case": f"{controller}{' + SMDO' if observer else ''}",
        "duration_s": duration,
        "verdict": summary.get("verdict"),
        "verdict_reasons": summary.get("verdict_reasons"),
        "steps": summary.get("steps"),
        "missed_frames": summary.get("missed_frames"),
        "time_outside_bound_s": tracking.get("time_outside_bound_s"),
        "peak_error_rad": tracking.get("peak_error_rad"),
        "rms_error_after_tf_rad": tracking.get("rms_error_after_tf_rad"),
        "peak_applied_torque_Nm": actuation.get("peak_applied_torque_Nm"),
        "saturated_steps": actuation.get("saturated_steps"),
        "brakes_range": [actuation.get("brakes_min"), actuation.get("brakes_max")],
        "brake_rate_max_per_s": actuation.get("brake_rate_max_per_s"),
        "deflection_rate_limit_per_s": actuation.get("deflection_rate_per_s"),
        "in_process": {
            "time_outside_bound_s": inproc.get("time_outside_bound_s"),
            "peak_error_rad": inproc.get("peak_error_rad"),
            "finite": inproc.get("finite"),
        },
        "wall_s": round(wall, 2),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=1.0, help="at most this long per scenario (s)")
    p.add_argument("--scenarios", nargs="*", help="default: every demo and paper closed-loop scenario")
    p.add_argument("--realtime", action="store_true", help="also run demo_brakes in real time")
    p.add_argument("--out", help="keep each run's directory under this one (default: a temporary one)")
    args = p.parse_args(argv)
    names = args.scenarios or paper_and_demo_scenarios()
    runs = []
    with tempfile.TemporaryDirectory(prefix="bench-brakes-") as scratch:
        tmp = args.out or scratch
        for name in names:
            runs.append(bench_case(name, args.duration, "lockstep", Path(tmp) / name))
            print(json.dumps(runs[-1]), file=sys.stderr)
        if args.realtime:
            runs.append(bench_case("demo_brakes", args.duration, "realtime", Path(tmp) / "demo_brakes-rt"))
    ran = [r for r in runs if r["verdict"] in ("healthy", "degraded")]
    print(
        json.dumps(
            {
                "load_average": os.getloadavg(),
                "runs": runs,
                "target": "every scenario runs to its end with brake actuation (verdict healthy or degraded)",
                "met": len(ran) == len(runs),
                "peak_applied_torque_Nm_max": float(
                    np.nanmax([r["peak_applied_torque_Nm"] or np.nan for r in runs])
                ),
            },
            indent=2,
        )
    )
    return 0 if len(ran) == len(runs) else 1


if __name__ == "__main__":
    sys.exit(main())
