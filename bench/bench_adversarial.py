"""Adversarial sequences at the servo emulator and the plausibility gates; prints JSON.

Target (docs/integrity.md): over 1,000 random adversarial sequences (absurd values, gaps, forward
jumps), 0 non-finite values reach the plant's state or a servo, and 0 wrong gate decisions.

- ``servo``: ``--sequences`` sequences of 20 commands each to the three BLDC servos as the bridge
  drives them (clipped to the 1e8 N m cap; a gap of ``n`` steps held for ``(n - 1) h``, then one
  period): torques from normal ones to +-1e300, inf and NaN; gaps of 1 to 1000 steps; forward
  jumps of up to 100,000 steps. Reported: non-finite values and angles beyond the travel in the
  servo state or output (target 0), and the longest single call (a forward jump).
- ``plant``: the same number of sequences of 200 delivered torques (one in eight absurd) to the
  second-order plant behind the plant server's gate (:func:`hil.core.plausibility.torque_violation`,
  failsafe hold). Reported: non-finite plant states (target 0), and refusals that do not match
  the absurd torques sent (wrong decisions, target 0).
- ``controller``: sequences of 200 measurements of a turning body (rates up to 0.5 rad/s, as the
  paper's runs) with absurd values, gaps of up to 50 steps and forward jumps of up to 10 s injected, to
  the measurement gate and the compiled FPBSMC + SMDO. Reported: non-finite torques or D_hat
  (target 0), absurd measurements accepted and plausible ones rejected (target 0 each), and SMDO
  restarts (the body is open loop: it does not answer the torque, so the SMDO's estimate grows
  with the command until a step would overflow, and it restarts).
- ``processes`` (skipped with ``--no-processes``): a real-time run of the demo (``--seconds``)
  while an adversary sends ``--datagrams`` absurd DELIVERED, STATE and COMMAND datagrams (valid
  CRC, steps near the plant's) to the plant, the controller and the bridge. Reported: non-finite
  values in the plant's ground truth, the bridge's servo and delivered torques and the controller's
  commands (target 0), what each gate counted, and each process's exit code.
"""

from __future__ import annotations

import argparse
import json
import socket
import tempfile
import time
from pathlib import Path

import numpy as np

from hil.config.scenario import build_control, build_reference, load_scenario
from hil.core.bldc import ServoBank, ServoConfig
from hil.core.plants.base import Measurement
from hil.core.plants.second_order import SecondOrderPlant
from hil.core.plausibility import (
    COMMAND_CAP_NM,
    ENVELOPE,
    MeasurementGate,
    MeasurementLimits,
    delivered_torque_limit,
    state_violation,
    torque_violation,
)

ABSURD = np.array([1e300, -1e300, np.inf, -np.inf, np.nan, 1e12, -1e12, 1e9])
H = 0.001


def _torque(rng: np.random.Generator, absurd_share: float) -> np.ndarray:
    torque = rng.normal(0.0, 1e5, 3)
    if rng.random() < absurd_share:
        torque[rng.integers(3)] = rng.choice(ABSURD)
    return torque


def servo(sequences: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    config = ServoConfig()
    travel = config.travel_rad
    nonfinite = beyond = 0
    longest_s = 0.0
    warm = ServoBank((config, config, config))  # compile (or load) the kernels before timing them
    warm.hold(H)
    warm.deliver(np.zeros(3), H)
    for _ in range(sequences):
        servos = ServoBank((config, config, config))
        for _ in range(20):
            draw = rng.random()
            gap = (
                1
                if draw < 0.6
                else (int(rng.integers(2, 1001)) if draw < 0.98 else int(rng.integers(1000, 100_001)))
            )
            command = np.clip(_torque(rng, 0.3), -COMMAND_CAP_NM, COMMAND_CAP_NM)  # NaN stays NaN
            start = time.perf_counter()
            if gap > 1:
                servos.hold((gap - 1) * H)
            out = servos.deliver(command, H)
            longest_s = max(longest_s, time.perf_counter() - start)
            state = servos.states
            values = [out, *(state[name] for name in ("current", "speed", "motor_angle", "angle", "command"))]
            nonfinite += sum(int((~np.isfinite(v)).sum()) for v in values)
            beyond += int((np.abs(servos.angles) > travel).sum())
    return {
        "sequences": sequences,
        "nonfinite_values": nonfinite,
        "angles_beyond_travel": beyond,
        "longest_call_ms": round(longest_s * 1e3, 2),
    }


def plant(sequences: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    scenario = load_scenario("iv_b2_fault_c")
    limit = delivered_torque_limit(COMMAND_CAP_NM, 0.0)
    nonfinite = wrong = refused = 0
    stopped = 0
    for _ in range(sequences):
        body = SecondOrderPlant(scenario.plant_inertia())
        held = np.zeros(3)
        for _ in range(200):
            torque = _torque(rng, 0.125)
            absurd = not np.isfinite(torque).all() or np.abs(torque).max() > limit
            reason = torque_violation(torque, limit)
            wrong += int((reason is not None) != absurd)
            if reason is None:
                held = torque
            else:
                refused += 1
            body.step(held, H)  # a refused torque: the failsafe holds the last good one
            nonfinite += int((~np.isfinite(body.state)).sum())
            if state_violation(body.state[:3], body.state[3:], None, ENVELOPE):
                stopped += 1
                break
    return {
        "sequences": sequences,
        "torques_refused": refused,
        "wrong_decisions": wrong,
        "nonfinite_state_values": nonfinite,
        "runs_stopped_out_of_envelope": stopped,
    }


def controller(sequences: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    scenario = load_scenario("demo_realtime")
    control = build_control(scenario, "fpbsmc", True)
    reference = build_reference(scenario)
    from controller_client.client import ControllerGates

    limits: MeasurementLimits = ControllerGates(scenario).limits
    nonfinite = accepted_absurd = rejected_plausible = resets = 0
    for _ in range(sequences):
        control.reset()
        reference.reset()
        gate = MeasurementGate(limits)
        t, attitude = 0.0, rng.normal(0.0, 0.1, 3)
        rate = rng.uniform(-0.5, 0.5, 3)
        last_t = 0.0
        for _ in range(200):
            draw = rng.random()
            steps = (
                1
                if draw < 0.8
                else (int(rng.integers(2, 51)) if draw < 0.97 else int(rng.integers(1000, 10_000)))
            )
            dt = steps * H
            acceleration = rng.uniform(-5.0, 5.0, 3)
            new_rate = np.clip(rate + acceleration * dt, -0.5, 0.5)
            attitude = attitude + 0.5 * (rate + new_rate) * dt
            rate = new_rate
            t += dt
            measured_attitude, measured_rate = attitude.copy(), rate.copy()
            absurd = rng.random() < 0.15
            if absurd:
                target = measured_attitude if rng.random() < 0.5 else measured_rate
                target[rng.integers(3)] = rng.choice(ABSURD)
            reason = gate.check(t, measured_attitude, measured_rate)
            accepted_absurd += int(absurd and reason is None)
            rejected_plausible += int(not absurd and reason is not None)
            if reason is not None:
                continue
            before = control.observer.resets
            out = control.step(
                t, Measurement(measured_attitude, measured_rate), reference.sample(t), t - last_t
            )
            last_t = t
            resets += control.observer.resets - before
            nonfinite += int(
                (~np.isfinite(out.torque)).sum() + (~np.isfinite(out.disturbance_estimate)).sum()
            )
    return {
        "sequences": sequences,
        "nonfinite_commands": nonfinite,
        "absurd_accepted": accepted_absurd,
        "plausible_rejected": rejected_plausible,
        "observer_resets": resets,
    }


def processes(seconds: float, datagrams: int, tmp: Path, seed: int) -> dict:
    from hil.bench.launcher import Bench
    from hil.bench.options import BenchOptions
    from hil.io.protocol import FIELDS, ControlCode, MessageType, encode

    rng = np.random.default_rng(seed)
    bench = Bench(BenchOptions(duration=seconds, out=str(tmp / "run"), rerun="off", record=False))
    bench.start()
    bench.control(ControlCode.START)
    started = time.monotonic()
    time.sleep(0.3)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    # (process, kind, the steps around the plant's current one that its receiver takes as new)
    targets = [
        ("plant", MessageType.DELIVERED, (-1, 1)),
        ("controller", MessageType.STATE, (0, 3)),
        ("bridge", MessageType.COMMAND, (0, 3)),
    ]
    finite_absurd = ABSURD[np.isfinite(ABSURD)]  # a non-finite value never decodes: absurd finite ones
    for i in range(datagrams):
        process, kind, (low, high) = targets[i % 3]
        values = np.zeros((len(FIELDS[kind]), 3))
        values[rng.integers(len(values)), rng.integers(3)] = rng.choice(finite_absurd)
        step = max(int((time.monotonic() - started) * 1000) + int(rng.integers(low, high + 1)), 0)
        sock.sendto(encode(kind, step + 1, step, step * 1_000_000, values=values), bench.address(process))
        time.sleep((seconds - 0.8) / datagrams)
    sock.close()
    bench.wait()
    summary = bench.collect()
    run = tmp / "run"
    plant_npz, bridge_npz, controller_npz = (
        np.load(run / f"{n}.npz") for n in ("plant", "bridge", "controller")
    )
    reports = {n: json.loads((run / f"{n}.json").read_text()) for n in ("plant", "bridge", "controller")}
    return {
        "seconds": seconds,
        "datagrams": datagrams,
        "nonfinite_plant_state": int((~np.isfinite(plant_npz["truth"])).sum()),
        "nonfinite_servo_or_delivered": int(
            (~np.isfinite(bridge_npz["servo"])).sum() + (~np.isfinite(bridge_npz["delivered"])).sum()
        ),
        "nonfinite_commands": int((~np.isfinite(controller_npz["torque"])).sum()),
        "plant_torque_rejected": reports["plant"].get("torque_rejected"),
        "controller_measurements_rejected": reports["controller"].get("rejected_measurements"),
        "bridge_commands_clipped": reports["bridge"].get("commands_clipped"),
        "steps": summary.get("steps"),
        "verdict": summary.get("verdict"),
        "failure": bench.failure,
        "exit_codes": {n: p.returncode for n, p in bench.procs.items()},
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sequences", type=int, default=1000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--seconds", type=float, default=3.0, help="the real-process run's length")
    p.add_argument("--datagrams", type=int, default=600, help="absurd datagrams during the real-process run")
    p.add_argument("--no-processes", action="store_true", help="in process only")
    a = p.parse_args()
    out: dict = {
        "servo": servo(a.sequences, a.seed),
        "plant": plant(a.sequences, a.seed),
        "controller": controller(a.sequences, a.seed),
    }
    if not a.no_processes:
        with tempfile.TemporaryDirectory() as tmp:
            out["processes"] = processes(a.seconds, a.datagrams, Path(tmp), a.seed)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
