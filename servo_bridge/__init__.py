"""servo_bridge: torque commands to servos (BLDC emulator, :mod:`hil.core.bldc`), delivered torque out.

Run it with ``hil bridge --help`` or ``servo-bridge``; see :mod:`servo_bridge.bridge`. The MAVLink
backend for a scaled vehicle's servos is :mod:`servo_bridge.mavlink_backend`.
"""
