"""plant_server: the real-time / lockstep process that steps the plant (issue 4; not built yet).

The plant models it will step live in :mod:`hil.plants`.
"""
