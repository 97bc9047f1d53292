"""Keep the CPUs awake for a run: the kernel's CPU latency request (PM QoS, ``/dev/cpu_dma_latency``).

On this kind of machine a vCPU with nothing to run idles in ``haltpoll``: it polls for a short
while, then halts, and a halted vCPU takes tens to hundreds of microseconds to run again (a VM
exit and the host's scheduler). Every hand-off of the loop to the other CPU pays that wake-up, as
do the plant's timer and the netem proxy's releases. Writing a latency of 0 us to
``/dev/cpu_dma_latency`` and keeping the file open is the kernel's interface for a process that
needs the CPUs to wake at once (``Documentation/power/pm_qos_interface.rst``; ``cyclictest`` does
the same): while it is held, cpuidle picks only states with an exit latency of 0 (``POLL``), so an
idle CPU polls instead of halting. Closing the file, the process's exit included, drops the
request: nothing outlives the run.

The cost: an idle CPU burns its time polling (on a VM, the host's time). The request is for the
whole machine, not one process. It needs write access to the device (root, or a udev rule): when
it cannot be held, the run goes on and the report says why (``held`` false, ``reason``).

``hil run --cpu-latency hold`` (the default) holds it from before the processes start until they
have stopped; ``hil host-check`` holds it the same way while it measures, so its figures describe
the host the runs see. Measured effect: docs/bench.md ("The CPUs' idle states").
"""

from __future__ import annotations

import os
import stat
import struct
from pathlib import Path
from typing import Any

DEVICE = Path("/dev/cpu_dma_latency")
CPUIDLE = Path("/sys/devices/system/cpu/cpuidle/current_driver")
MODES = ("hold", "off")
MISC_MAJOR = 10  # the kernel's misc devices, /dev/cpu_dma_latency among them
LATENCY_US = 0
"""The latency asked for: 0 us, only idle states that wake at once (polling)."""


class CpuLatency:
    """A context manager: ``with CpuLatency("hold") as held:`` holds the request for the block (on
    the kernel's device only, read back: ``held`` only when the kernel reports 0 us); ``"off"``
    holds nothing. :attr:`status` (also what ``__enter__`` returns) is the report's
    ``cpu_latency`` block: ``mode``, ``held``, ``latency_us``, the idle driver, and ``reason``
    when a hold was asked for and could not be taken."""

    def __init__(self, mode: str = "hold", device: Path = DEVICE) -> None:
        if mode not in MODES:
            raise ValueError(f"cpu latency mode {mode!r}: one of {', '.join(MODES)}")
        self.mode = mode
        self.device = Path(device)
        self.fd: int | None = None
        self.status: dict[str, Any] = {"mode": mode, "held": False, "idle_driver": idle_driver()}

    def __enter__(self) -> dict[str, Any]:
        return self.hold()

    def hold(self) -> dict[str, Any]:
        """Take the request (``"hold"``; ``"off"`` takes nothing) until :meth:`release`; the status."""
        if self.mode == "hold" and self.fd is None:
            problem = not_the_device(self.device)
            if problem is not None:
                self.status["reason"] = f"{self.device}: {problem}"
                return self.status
            try:
                fd = os.open(self.device, os.O_WRONLY | os.O_CLOEXEC)
            except OSError as exc:
                self.status["reason"] = f"{self.device}: {exc.strerror or exc}"
                return self.status
            try:
                os.write(fd, struct.pack("=i", LATENCY_US))
            except OSError as exc:
                os.close(fd)
                self.status["reason"] = f"{self.device}: write: {exc.strerror or exc}"
                return self.status
            taken = current_request_us(self.device)
            if taken != LATENCY_US:  # not the kernel's PM QoS device, or another request won
                os.close(fd)
                self.status["reason"] = f"{self.device}: the request reads back as {taken}, not {LATENCY_US}"
                return self.status
            self.fd = fd
            self.status.update(held=True, latency_us=taken)
        return self.status

    def __exit__(self, *exc_info: object) -> None:
        self.release()

    def release(self) -> None:
        """Drop the request (closing the file is what drops it); idempotent."""
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def not_the_device(device: Path) -> str | None:
    """Why ``device`` is not the kernel's PM QoS CPU latency device (a misc character device,
    major 10), or None when it is: a plain file or ``/dev/null`` would take the write and hold
    nothing."""
    try:
        st = os.stat(device)
    except OSError as exc:
        return exc.strerror or str(exc)
    if not stat.S_ISCHR(st.st_mode) or os.major(st.st_rdev) != MISC_MAJOR:
        return "not the kernel's PM QoS device (a misc character device)"
    return None


def current_request_us(device: Path = DEVICE) -> int | None:
    """The machine's CPU latency target as the kernel reads it back (the aggregate of every request
    held: 0 while a 0 us request is), or None when the file gives no 4-byte value (not the device)."""
    try:
        with open(device, "rb") as f:
            data = f.read(4)
    except OSError:
        return None
    return struct.unpack("=i", data)[0] if len(data) == 4 else None


def idle_driver() -> str | None:
    """The cpuidle driver (``haltpoll`` on this kind of VM, ``intel_idle`` or ``acpi_idle`` on
    hardware), or None where the kernel has no cpuidle."""
    try:
        return CPUIDLE.read_text().strip() or None
    except OSError:
        return None


def describe(status: dict[str, Any]) -> str:
    """One line for a run's printout."""
    if status.get("held"):
        latency, driver = status.get("latency_us", 0), status.get("idle_driver")
        return f"CPU idle: held awake (latency request {latency} us, idle driver {driver})"
    if status.get("mode") == "off":
        return f"CPU idle: not held (--cpu-latency off; idle driver {status.get('idle_driver')})"
    return f"CPU idle: NOT held ({status.get('reason')}); wake-ups of idle CPUs add to the loop's latency"
