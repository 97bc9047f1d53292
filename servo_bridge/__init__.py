"""servo_bridge: torque commands to servo commands, BLDC emulator or MAVLink (issues 4, 7; not built yet).

The ideal fault actuator (6) it will extend lives in :mod:`hil.faults`.
"""
