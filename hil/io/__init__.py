"""What crosses a process boundary: the wire protocol, keys, telemetry schemas, MCAP files, the Rerun
mapping, log replay and provenance.
"""
