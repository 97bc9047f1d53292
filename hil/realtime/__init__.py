"""The real-time machinery the bench processes share: the UDP transport and its wait strategies, the
process node (reports, row logs, common options) and the timing policy (time scale, timeouts).
"""
