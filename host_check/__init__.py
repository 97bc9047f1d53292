"""The host check process: how much this machine stalls a 1 kHz loop (spin and timer probes)."""
