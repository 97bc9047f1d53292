"""`hil vehicle`: the flight controller beside its vehicle file.

- ``hil vehicle params --vehicle FILE``: the parameter file (``NAME,VALUE``) that makes the flight
  controller match the vehicle file (``SERVOn_FUNCTION``, ``MIN``, ``MAX``, ``TRIM``, ``REVERSED``),
  to load in a ground station (Mission Planner, QGroundControl, MAVProxy ``param load``).
- ``hil vehicle check --device URL --vehicle FILE``: reads those parameters from the vehicle
  (PARAM_REQUEST_READ) and reports each against the file; asks for the streams the bridge needs and
  reports the rates granted (and the vehicle's STATUSTEXT when it denies one); reads the pilot's RC
  input (the manual-mode switch) and, for ``rc_override``, the flight inputs (``RCMAP_*``). It
  commands nothing. Exit 0 when the bridge would start, 2 when the file and the vehicle disagree,
  1 when the vehicle does not answer.
- ``hil vehicle setup-signing --device URL --signing-key FILE``: installs the key on the vehicle
  with SETUP_SIGNING, as ground stations do, over channel 0 (USB: ArduPilot takes a key from a
  private link only), then checks that the vehicle signs with it.
"""

from __future__ import annotations

import argparse
import sys
import time

from hil.config.loading import ConfigError
from hil.config.vehicle import expected_parameters, load_vehicle, parameter_file
from hil.realtime import options as checks  # the argparse types, defined once


def _servos(args, probe: bool = True, key: str | None = None):
    from hil.config.scenario import build_fault_schedule, load_scenario
    from hil.core.faults import FaultyActuator
    from hil.realtime.node import Node
    from servo_bridge.mavlink_backend import MavlinkServos

    faulty = FaultyActuator(build_fault_schedule(load_scenario("mavlink_no_fault")))
    node = Node("vehicle", None)
    return MavlinkServos(
        load_vehicle(args.vehicle),
        args.device,
        faulty,
        node,
        1.0 / args.rate,
        lockstep=False,
        baud=args.baud,
        signing_key=key,
        wait_s=args.wait_s,
        probe=probe,
    )


def check(args) -> int:
    from servo_bridge.mavlink_backend import FLIGHT_INPUTS, VehicleError

    vehicle = load_vehicle(args.vehicle)
    servos = _servos(args, key=args.signing_key)
    expected = expected_parameters(vehicle)
    servos._read_parameters([*expected, "SCHED_LOOP_RATE", "RC_OVERRIDE_TIME", *FLIGHT_INPUTS])
    if not servos.params:
        raise servos._no_answer("PARAM_REQUEST_READ")
    print(f"vehicle on {args.device} against {vehicle.source_path}:")
    bad = 0
    for name, value in expected.items():
        got = servos.params.get(name)
        ok = got == value
        bad += not ok
        shown = "not reported" if got is None else f"{got:g}"
        print(f"  {name:18s} file {value:6g}  vehicle {shown:>12s}  {'ok' if ok else 'MISMATCH'}")
    for name in ("SCHED_LOOP_RATE", "RC_OVERRIDE_TIME", *FLIGHT_INPUTS):
        print(f"  {name:18s} {servos.params.get(name, float('nan')):g}")
    problems = []
    try:
        servos._check_flight_inputs()
        servos._request_streams()
        for name, stream in servos.streams.items():
            said = (
                f"; DENIED from {stream['denied_ms'][0]} ms: {stream['statustext']!r}"
                if stream["denied_ms"]
                else ""
            )
            print(
                f"  stream {name}: asked {stream['asked_ms']:g} ms, granted {stream['granted_ms']:g} ms{said}"
            )
        servos._wait_for(lambda: servos.rc_count > 0, 2.0)
        m = vehicle.manual
        print(f"  manual-mode switch: RC {m.mode_channel} = {servos.rc.get(m.mode_channel)} us")
        servos._check_manual_switch()
    except VehicleError as exc:
        problems.append(str(exc))
    for text in problems:
        print(f"  problem: {text}")
    verdict = (
        "the bridge would start"
        if not (bad or problems)
        else f"{bad} mismatch(es), {len(problems)} problem(s)"
    )
    print(f"  -> {verdict}")
    servos.link.close()
    return 0 if not (bad or problems) else 2


def setup_signing(args) -> int:
    from hil.io.keys import read_key
    from servo_bridge.mavlink_link import VehicleLink, mavlink

    key = read_key(args.signing_key)
    vehicle = load_vehicle(args.vehicle).vehicle
    link = VehicleLink(args.device, vehicle.target_system, vehicle.target_component, args.baud)
    # initial timestamp: 10 us units since 2015-01-01 (MAVLink signing)
    stamp = int((time.time() - 1420070400) * 1e5)
    for _ in range(3):
        link.mav.setup_signing_send(vehicle.target_system, vehicle.target_component, key, stamp)
        time.sleep(0.1)
    link.close()
    signed = VehicleLink(args.device, vehicle.target_system, vehicle.target_component, args.baud, key)
    end = time.monotonic() + args.wait_s
    last = 0.0
    while time.monotonic() < end and signed.signing()["good"] == 0:
        if time.monotonic() - last > 0.5:  # a UDP vehicle answers the links it hears from
            signed.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            last = time.monotonic()
        signed.poll()
        time.sleep(0.01)
    good = signed.signing()["good"]
    signed.close()
    if good:
        print(f"signing key installed on {args.device}: the vehicle signs with it ({good} good signatures)")
        return 0
    print(
        f"no message signed with the key came back from {args.device} within {args.wait_s:g} s: "
        "ArduPilot takes SETUP_SIGNING on channel 0 (USB) only",
        file=sys.stderr,
    )
    return 1


def build_parser() -> argparse.ArgumentParser:
    parser = checks.Parser(prog="hil vehicle", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("params", help="the parameter file that makes the flight controller match the file")
    p.add_argument("--vehicle", default="standin", help="vehicle file (name in hil/vehicles or a path)")
    p.add_argument("--out", help="write it here (default: stdout)")
    for name, text in (
        ("check", "the vehicle's SERVOn_* parameters, streams and RC input against the vehicle file"),
        ("setup-signing", "install a MAVLink 2 signing key on the vehicle (USB, channel 0)"),
    ):
        p = sub.add_parser(name, help=text)
        p.add_argument(
            "--device",
            required=True,
            type=checks.mavlink_device,
            metavar="URL",
            help="udpout:/udpin:/tcp:HOST:PORT or /dev/tty*",
        )
        p.add_argument("--vehicle", default="standin", help="vehicle file (name in hil/vehicles or a path)")
        p.add_argument("--baud", type=checks.COUNT, default=115200, help="serial baud rate")
        p.add_argument(
            "--wait-s", type=checks.POSITIVE, default=5.0, help="how long to wait for the vehicle (s)"
        )
        p.add_argument("--signing-key", required=name == "setup-signing", help="MAVLink 2 signing key file")
        if name == "check":
            p.add_argument(
                "--rate", type=checks.POSITIVE, default=1000.0, help="the control rate to ask streams at (Hz)"
            )
        else:
            p.set_defaults(rate=1000.0)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "params":
            text = parameter_file(load_vehicle(args.vehicle))
            if args.out:
                from pathlib import Path

                Path(args.out).write_text(text)
            else:
                print(text, end="")
            return 0
        return check(args) if args.command == "check" else setup_signing(args)
    except ConfigError as exc:
        print(f"hil vehicle: config error: {exc}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as exc:
        print(f"hil vehicle: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:  # VehicleError: the vehicle refused or never answered
        print(f"hil vehicle: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
