"""Cost of one RK4 step (1 ms) of the 9-DOF model, in-process; prints JSON.

Cases, in one run so that their ratios are meaningful on a noisy machine:
- ``kernel``: the compiled RK4 step (numba) called directly, returning a new state;
- ``kernel_in_place``: ``rk4_into``, the allocation-free step the batch simulator calls (in place,
  with a workspace);
- ``plant``: ``NineDofPlant.step`` (what the plant server calls), including its Python wrapper;
- ``interpreted``: the same kernel source run by the Python interpreter (a child process with
  ``NUMBA_DISABLE_JIT=1``): what the model costs without compilation;
- ``second_order``: the second-order plant's step, for scale.
Target: median of ``plant`` at most 50 us, i.e. under 5 % of a core at 1 kHz.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np

from hil.config.parameters import load_parameter_set, trim_state
from hil.core.plants import nine_dof_kernel as kernel
from hil.core.plants.nine_dof import NineDofModel, NineDofPlant
from hil.core.plants.second_order import SecondOrderPlant


def measure(step, repeats: int) -> dict:
    for _ in range(min(200, repeats)):
        step()
    samples = np.empty(repeats)
    clock = time.perf_counter_ns
    for i in range(repeats):
        t0 = clock()
        step()
        samples[i] = clock() - t0
    samples /= 1e3
    return {
        "median_us": float(np.median(samples)),
        "p99_us": float(np.percentile(samples, 99)),
        "mean_us": float(samples.mean()),
        "samples": repeats,
    }


def main() -> None:
    params = load_parameter_set("heavy")
    model = NineDofModel(params)
    x0 = trim_state("heavy")
    plant = NineDofPlant(model, x0)
    tau = np.array([0.0, 0.0, 1e4])
    arrays = model._arrays()
    brakes = model.brakes
    state = {"x": x0.copy()}

    def kernel_step():
        state["x"] = kernel.rk4_step(0.0, state["x"], 0.001, tau, brakes, *arrays)

    workspace = kernel.rk4_workspace()
    in_place = x0.copy()

    def kernel_in_place():
        kernel.rk4_into(0.0, in_place, 0.001, tau, brakes, *arrays, *workspace)

    if os.environ.get("NUMBA_DISABLE_JIT") == "1":
        print(json.dumps(measure(kernel_step, 300)))
        return
    child = subprocess.run(
        [sys.executable, __file__],
        env={**os.environ, "NUMBA_DISABLE_JIT": "1"},
        capture_output=True,
        text=True,
        check=True,
        timeout=600,
    )

    second = SecondOrderPlant(params.effective_parafoil_inertia())
    results = {
        "kernel": measure(kernel_step, 20000),
        "kernel_in_place": measure(kernel_in_place, 20000),
        "plant": measure(lambda: plant.step(tau, 0.001), 20000),
        "interpreted": json.loads(child.stdout),
        "second_order": measure(lambda: second.step(tau, 0.001), 20000),
    }
    median = results["plant"]["median_us"]
    print(
        json.dumps(
            {
                "benchmark": "nine_dof_rk4_step",
                "dt_s": 0.001,
                "cases": results,
                "speedup_compiled_over_interpreted": results["interpreted"]["median_us"]
                / results["kernel"]["median_us"],
                "core_fraction_at_1kHz": median * 1e-6 * 1000.0,
                "target_median_us": 50.0,
                "target_met": median <= 50.0,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
