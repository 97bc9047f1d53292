"""Data as TOML, loaded and checked in one place: scenarios, parameter sets, vehicles.

Builds the blocks of :mod:`hil.core` from a scenario. Imports only :mod:`hil.core`.
"""
