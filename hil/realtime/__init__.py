"""The real-time machinery the bench processes share: the UDP transport and its wait strategies, the
process node (reports, row logs), the processes' command-line options and default ports, and the
timing policy (time scale, timeouts).
"""
