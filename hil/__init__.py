"""parafoil-hil: the library.

The math modules (plants, faults, references, observer, controllers) hold no sockets, clocks or
files: each is a block with explicit state and parameters, so the same objects run in the
in-process simulator, the lockstep bench and the real-time bench.
"""

__version__ = "0.1.0"

AXES = ("roll", "pitch", "yaw")
