"""plant_server: steps the 9-DOF (or second-order) plant in real time or lockstep over UDP.

Run it with ``hil plant --help`` or ``plant-server``; the loop is :mod:`plant_server.server`.
"""
