"""The controller client's per-step path against the general one it replaces, value for value.

- the compiled checks (the arrival envelope of a STATE, the gate's accepted measurement, the
  finiteness of a COMMAND) equal their numpy formulations on values with an absurd entry in every
  position;
- the compiled stack's output arrays are its own each step, and its reset (in place) equals a new
  stack;
- a real :class:`ControllerClient` on a real socket, fed real STATE datagrams (a rejected jump, an
  implausible state and a duplicate among them), sends exactly the COMMAND that the in-process stack,
  reference and :func:`hil.io.protocol.payload` give, and logs the same rows: every law, SMDO on
  and off, and an actuation whose applied torque is fed back.
"""

from __future__ import annotations

import argparse
import socket

import numpy as np
import pytest

from hil.config.scenario import build_control, build_reference, feed_back, load_scenario
from hil.core.plants.base import Measurement
from hil.core.plausibility import (
    ENVELOPE,
    MeasurementGate,
    MeasurementLimits,
    all_finite,
    measurement_code,
)
from hil.io.protocol import FIELDS, INDEX, MessageType, decode, encode, payload

ABSURD = [1e300, -1e300, np.inf, -np.inf, np.nan, 1e9, -1e9, 60.0, 150.0, 1e-300]
STATE = MessageType.STATE
ROW = INDEX[STATE]


def _state_values(rng: np.random.Generator) -> np.ndarray:
    values = rng.normal(0.0, 0.5, (len(FIELDS[STATE]), 3))
    return values


def test_the_arrival_envelope_in_one_call_equals_the_bounds_then_the_applied_torque():
    """``state_problem`` against what the client checked before: ``envelope_problem`` on attitude
    and rate, then ``np.abs(applied).max() > reach`` (finite values: decoding refuses the rest)."""
    from controller_client.client import STATE_ROWS

    gate = MeasurementGate(MeasurementLimits(ENVELOPE, 100.0))
    rng = np.random.default_rng(3)
    seen = set()
    for reach in (np.inf, 5.0, 0.1):
        for row in (ROW["attitude"], ROW["attitude_rate"], ROW["applied_torque"], ROW["position"]):
            for axis in range(3):
                for value in ABSURD:
                    values = _state_values(rng)
                    values[row, axis] = value
                    old = gate.envelope_problem(values[ROW["attitude"]], values[ROW["attitude_rate"]])
                    applied = values[ROW["applied_torque"]]
                    if old is None and np.abs(applied).max() > reach:
                        old = "applied_torque_bound"
                    if old is None and np.isnan(applied).any():  # never decoded; np.max let it through
                        old = "applied_torque_bound"
                    assert gate.state_problem(values, STATE_ROWS, reach) == old, (reach, row, value)
                    seen.add(old)
    assert seen == {None, "nonfinite", "attitude_bound", "rate_bound", "applied_torque_bound"}


def test_the_gate_moves_its_reference_only_on_an_accepted_measurement():
    limits = MeasurementLimits(ENVELOPE, 100.0)
    gate = MeasurementGate(limits)
    rng = np.random.default_rng(4)
    last_attitude, last_rate, last_time, started = np.zeros(3), np.zeros(3), 0.0, False
    codes = set()
    for k in range(1, 400):
        t = k * 1e-3
        attitude, rate = last_attitude + rng.normal(0, 1e-4, 3), last_rate + rng.normal(0, 0.05, 3)
        if k % 7 == 0:
            (attitude if k % 2 else rate)[k % 3] = ABSURD[k % len(ABSURD)]
        if k % 11 == 0:
            rate = rate + 5.0  # a jump no body makes in a step
        code = measurement_code(
            attitude, rate, last_attitude, last_rate, t - last_time if started else 0.0,
            ENVELOPE.attitude_rad, ENVELOPE.rate_rad_s, limits.acceleration_rad_s2,
        )  # fmt: skip
        given = attitude.copy(), rate.copy()
        assert gate.check(t, attitude, rate) == (None, "nonfinite", "attitude_bound", "rate_bound",
                                                 "rate_jump", "attitude_jump")[code]  # fmt: skip
        assert np.array_equal(attitude, given[0], equal_nan=True)  # not written
        assert np.array_equal(rate, given[1], equal_nan=True)
        if code == 0:
            last_attitude, last_rate, last_time, started = attitude.copy(), rate.copy(), t, True
        assert np.array_equal(gate._last_attitude, last_attitude) and np.array_equal(
            gate._last_rate, last_rate
        )
        assert gate.last_time == last_time and gate.started == started
        codes.add(code)
    assert codes == {0, 1, 2, 3, 4, 5}  # every reason


@pytest.mark.parametrize("shape", [(5, 3), (3,), (8, 3)])
def test_the_compiled_finiteness_check_equals_numpys_in_every_position(shape):
    values = np.random.default_rng(5).normal(0.0, 1e3, shape)
    assert all_finite(values)
    for index in np.ndindex(shape):
        for bad in (np.nan, np.inf, -np.inf, 1e308):
            v = values.copy()
            v[index] = bad
            assert all_finite(v) == bool(np.isfinite(v).all())


@pytest.mark.parametrize("law", ["fpbsmc", "smc"])
def test_the_compiled_stacks_output_is_new_each_step_and_its_reset_is_a_new_stack(law):
    scenario = load_scenario("demo_realtime")
    stack, fresh = build_control(scenario, law, True), build_control(scenario, law, True)
    reference = build_reference(scenario)
    measurement = Measurement(np.full(3, 0.02), np.full(3, 0.1))
    first = stack.step(0.0, measurement, reference.sample(0.0), 1e-3)
    kept = {name: getattr(first, name).copy() for name in ("torque", "disturbance_estimate")}
    state = stack.state
    for k in range(1, 30):
        out = stack.step(k * 1e-3, measurement, reference.sample(k * 1e-3), 1e-3)
        assert not np.shares_memory(out.torque, first.torque)
        assert not np.shares_memory(out.torque, stack.state) and not np.shares_memory(out.torque, stack._out)
    for name, value in kept.items():
        assert np.array_equal(getattr(first, name), value)  # a later step did not write it
    record = stack._out[0]  # the kernel's output record: the output carries each of its fields
    assert np.array_equal(out.torque, record["torque"])
    assert np.array_equal(out.disturbance_estimate, record["disturbance_estimate"])
    assert np.array_equal(out.diagnostics["epsilon"], record["epsilon"])
    assert np.array_equal(out.diagnostics["surface"], record["surface"])
    if out.bound is not None:
        assert np.array_equal(out.bound, record["bound"]) and out.breached is not None
        assert out.breached.dtype == bool and np.array_equal(out.breached, record["breached"] > 0)
    assert (out.bound is None) == (law == "smc")
    stack.reset()
    assert stack.state is state and np.array_equal(stack.state, fresh.state)
    assert stack.observer is not None and stack.observer.resets == 0


# --- the client on a real socket against the in-process stack ------------------------------------


def _client(tmp_path, law: str, smdo: str, bridge: str, actuation: str | None):
    from controller_client.client import ControllerClient, add_arguments
    from hil.realtime.node import Node
    from hil.realtime.options import Parser

    parser = Parser(prog="test")
    add_arguments(parser)
    argv = ["--bind", "127.0.0.1:0", "--bridge", bridge, "--controller", law, "--smdo", smdo]
    argv += ["--out", str(tmp_path)] + (["--actuation", actuation] if actuation else [])
    args: argparse.Namespace = parser.parse_args(argv)
    client = ControllerClient(args, Node("controller", tmp_path))
    client.warm_up()
    client.reference.reset()
    return client


@pytest.mark.parametrize(
    ("law", "smdo", "actuation"),
    [("fpbsmc", "on", None), ("fpbsmc", "off", None), ("smc", "on", None), ("bsmc", "off", None),
     ("pbc", "on", None), ("fpbsmc", "on", "limited")],
)  # fmt: skip
def test_the_clients_commands_and_rows_equal_the_in_process_stacks(tmp_path, law, smdo, actuation):
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.settimeout(2.0)
    client = _client(tmp_path, law, smdo, "{}:{}".format(*sink.getsockname()), actuation)
    scenario, h = client.scenario, client.h
    control = build_control(scenario, law, smdo == "on")
    reference = build_reference(scenario)
    source = ("127.0.0.1", 9)
    attitude, rate, torque = np.array([0.05, -0.03, 0.2]), np.zeros(3), np.zeros(3)
    inertia = np.diag(scenario.plant_inertia())
    values = np.zeros((len(FIELDS[STATE]), 3))
    expected_rows: list[np.ndarray] = []
    expected_diagnostics: dict[str, list[np.ndarray]] = {}
    last_used, answered, seq = -1, 0, 0
    for step in range(240):
        seq += 1
        values[ROW["attitude"]], values[ROW["attitude_rate"]] = attitude, rate
        reach = 0.5 * client.applied_reach  # what the actuation applied: within its reach
        values[ROW["applied_torque"]] = np.clip(0.9 * torque, -reach, reach)
        jump = step == 50
        if jump:
            values[ROW["attitude_rate"]] = rate + 40.0  # inside the envelope, a jump no body makes
        implausible = step == 90
        if implausible:
            values[ROW["attitude"], 1] = 1e3
        data = encode(STATE, seq, step, round(step * h * 1e9), values=values)
        client.handle(data, source)
        message, client.pending = client.pending, None
        if implausible:
            assert message is None  # refused on arrival, never answered
            continue
        assert message is not None
        client.process(message, client.pending_stamps)
        if jump:
            continue  # rejected by the gate before the SMDO: no reply, the next dt spans it
        t = step * h
        dt = h if last_used < 0 else (step - last_used) * h
        last_used = step
        sample = reference.sample(t)
        if actuation:
            feed_back(control, values[ROW["applied_torque"]].copy())
        out = control.step(t, Measurement(attitude.copy(), rate.copy()), sample, dt)
        bound = np.full(3, -1.0) if out.bound is None else out.bound
        expected = payload(
            MessageType.COMMAND, torque=out.torque, disturbance_estimate=out.disturbance_estimate,
            reference=sample.attitude, reference_rate=sample.rate, bound=bound,
        )  # fmt: skip
        reply = decode(sink.recv(2048))
        answered += 1
        assert reply.step == step and np.array_equal(reply.values, expected), step
        if step == 120:  # the same state again: the last command again, nothing computed
            client.handle(data, source)
            message, client.pending = client.pending, None
            if message is not None:
                client.process(message, client.pending_stamps)
            again = decode(sink.recv(2048))
            assert again.step == step and np.array_equal(again.values, expected)
        breached = np.zeros(3) if out.breached is None else np.asarray(out.breached, float)
        for name, value in out.diagnostics.items():
            expected_diagnostics.setdefault(name, []).append(value)
        expected_rows.append(np.concatenate([attitude, rate, sample.attitude, sample.rate, out.torque,
                                             out.disturbance_estimate, bound, breached]))  # fmt: skip
        torque = reply.field("torque").copy()
        attitude, rate = attitude + h * rate, rate + h * np.clip(torque / inertia, -20.0, 20.0)  # a plant
    client.finish()
    sink.close()
    logged = np.load(tmp_path / "controller.npz")
    columns = ("attitude", "rate", "reference", "reference_rate", "torque", "estimate", "bound", "breached")
    got = np.concatenate([logged[c].astype(float).reshape(len(logged["step"]), -1) for c in columns], axis=1)
    assert answered == len(expected_rows) == len(logged["step"])
    assert np.array_equal(got, np.array(expected_rows))
    assert expected_diagnostics.keys() == {"epsilon", "surface"}
    for name, values in expected_diagnostics.items():
        assert np.array_equal(logged[f"diagnostic_{name}"], np.array(values), equal_nan=True), name
    assert client.gates.rejected.count == 2  # the jump at the gate, the implausible state on arrival
    assert client.link.rejected.get("implausible", 0) == 1
