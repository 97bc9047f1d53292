"""Batch simulator and campaign speed; prints JSON.

Cases, in one run:
- ``batch_second_order``: FPBSMC + SMDO on the second-order plant, IV-B2 fault (c), 256 members
  (seeds) of 10 s each, one process pinned to one CPU. Target: >= 1000 simulated s per wall s.
- ``batch_nine_dof``: FPBSMC + SMDO on the heavy 9-DOF plant (``iv_b2_nine_dof_fault_c``), 256
  members of 1 s, one CPU. Target: >= 100 simulated s per wall s.
- ``scalar_*``: the scalar in-process simulator on one member of each, for the ratio.
- ``command_link``: the second-order batch (2 s members) with a plain link (delay + uniform
  jitter, vectorised) against a lossy one (``loss 5%``: drawn per member and step with its own
  ``Impairment``), runs alternated; the ratio is the cost of a general netem link.
- ``campaign``: the repository's ``iv_b2_comparison`` spec on a LocalCluster with 1 and then 2
  workers (fresh output directories). Target: under 10 minutes on this 2-core machine; the
  speed-up from 1 to 2 workers is reported.
Each batch case is repeated (``--repeats``, default 3): the median and the best are reported.

    python bench/bench_campaign.py [--repeats N] [--skip-campaign] [--members 256]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from hil.config.scenario import load_scenario
from hil.sim.batch import BatchCase, BatchSimulator, simulate_case
from hil.studies.campaign import load_spec, run_campaign


def _batch(name: str, duration: float, members: int, repeats: int) -> dict:
    scenario = replace(load_scenario(name).with_duration(duration), servo=None)
    cases = [BatchCase(scenario.with_seed(seed + 1), "fpbsmc", True) for seed in range(members)]
    BatchSimulator(cases[:2]).run()  # compile (or load the numba cache) outside the timing
    speeds = []
    for _ in range(repeats):
        simulator = BatchSimulator(cases)
        started = time.perf_counter()
        simulator.run()
        wall = time.perf_counter() - started
        speeds.append(members * duration / wall)
    started = time.perf_counter()
    simulate_case(cases[0])
    scalar = duration / (time.perf_counter() - started)
    return {
        "scenario": name,
        "members": members,
        "duration_s": duration,
        "simulated_s_per_wall_s_median": statistics.median(speeds),
        "simulated_s_per_wall_s_best": max(speeds),
        "all": speeds,
        "us_per_member_step_median": 1e6 * scenario.scenario.step_s / statistics.median(speeds),
        "scalar_simulator_s_per_wall_s": scalar,
        "batch_over_scalar": statistics.median(speeds) / scalar,
    }


def _command_link(members: int, repeats: int) -> dict:
    scenario = load_scenario("iv_b2_fault_c").with_duration(2.0)
    kinds = {
        "delay_jitter": {"delay_ms": 2.0, "jitter_ms": 1.0},
        "loss_5pct": {"delay_ms": 2.0, "jitter_ms": 1.0, "netem": "loss 5%"},
    }
    cases = {
        k: [BatchCase(scenario.with_seed(i + 1), "fpbsmc", True, **kw) for i in range(members)]
        for k, kw in kinds.items()
    }
    speeds: dict = {k: [] for k in kinds}
    for k in kinds:
        BatchSimulator(cases[k][:2]).run()
    for _ in range(repeats):  # alternated, so that the host's noise falls on both alike
        for k in kinds:
            simulator = BatchSimulator(cases[k])
            started = time.perf_counter()
            simulator.run()
            speeds[k].append(members * 2.0 / (time.perf_counter() - started))
    medians = {k: statistics.median(v) for k, v in speeds.items()}
    return {
        "members": members,
        "simulated_s_per_wall_s_median": medians,
        "all": speeds,
        "lossy_over_plain_wall_time": medians["delay_jitter"] / medians["loss_5pct"],
    }


def _campaign(workers: int) -> dict:
    spec = load_spec("iv_b2_comparison")
    out = Path(tempfile.mkdtemp(prefix=f"bench-campaign-{workers}-"))
    try:
        started = time.perf_counter()
        manifest = run_campaign(spec, out, workers=workers, progress=False, log=lambda *_: None)
        wall = time.perf_counter() - started
    finally:
        shutil.rmtree(out, ignore_errors=True)
    return {
        "workers": workers,
        "runs": manifest["runs"],
        "batches": manifest["batches"],
        "wall_s_including_cluster_start": wall,
        "wall_s_campaign": manifest["wall_s"],
        "simulated_s": manifest["simulated_s_computed"],
        "aggregate_speed_x": manifest["aggregate_speed_x"],
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--members", type=int, default=256)
    parser.add_argument("--skip-campaign", action="store_true")
    args = parser.parse_args()
    cpus = sorted(os.sched_getaffinity(0))
    pinned = cpus[-1]
    os.sched_setaffinity(0, {pinned})  # "one core"
    results = {
        "cpu": pinned,
        "batch_second_order": _batch("iv_b2_fault_c", 10.0, args.members, args.repeats),
        "batch_nine_dof": _batch("iv_b2_nine_dof_fault_c", 1.0, args.members, args.repeats),
        "command_link": _command_link(args.members, args.repeats),
    }
    os.sched_setaffinity(0, set(cpus))
    so, nd = results["batch_second_order"], results["batch_nine_dof"]
    so_speed, nd_speed = so["simulated_s_per_wall_s_median"], nd["simulated_s_per_wall_s_median"]
    results["targets"] = {
        "second_order_1000x": {"measured": so_speed, "met": so_speed >= 1000},
        "nine_dof_100x": {"measured": nd_speed, "met": nd_speed >= 100},
    }
    if not args.skip_campaign:
        one = _campaign(1)
        two = _campaign(2)
        results["campaign"] = {"one_worker": one, "two_workers": two}
        results["targets"]["campaign_under_10_min"] = {
            "measured_s": two["wall_s_including_cluster_start"],
            "met": two["wall_s_including_cluster_start"] < 600,
        }
        results["targets"]["speedup_1_to_2_workers"] = {
            "measured": one["wall_s_campaign"] / two["wall_s_campaign"],
        }
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
