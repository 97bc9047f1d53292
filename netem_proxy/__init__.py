"""The impairment proxy process: UDP on loopback through :mod:`hil.core.netem`, one impairment
per direction."""
