import numpy as np
import pytest

from hil.config.parameters import load_parameter_set


@pytest.fixture(scope="session")
def heavy_inertia() -> np.ndarray:
    return load_parameter_set("heavy").effective_parafoil_inertia()


@pytest.fixture
def full_inertia() -> np.ndarray:
    """A non-diagonal, positive-definite inertia: checks that nothing assumes a diagonal Ip."""
    return np.array([[1.4e5, 2.0e3, -1.5e3], [2.0e3, 1.1e4, 8.0e2], [-1.5e3, 8.0e2, 3.9e4]])


@pytest.fixture(scope="session", autouse=True)
def rerun_offline(tmp_path_factory):
    """Rerun's CLI and SDK read their analytics setting from XDG dirs: point every process of the
    test session (children inherit the environment) at a fresh config with analytics disabled,
    so no test talks to anything but 127.0.0.1 and the user's own config is untouched."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    base = tmp_path_factory.mktemp("xdg")
    os.environ["XDG_CONFIG_HOME"] = str(base / "config")
    os.environ["XDG_DATA_HOME"] = str(base / "data")
    rerun = Path(sys.executable).with_name("rerun")
    subprocess.run([str(rerun), "analytics", "disable"], capture_output=True, timeout=60, check=False)
    yield


# The loaded machine: `--load-cpus` (make test-loaded) starts one busy-loop process per CPU of the
# affinity set before the first test and stops them after the last, so that the suite runs on a
# host with no idle CPU. A test that fails only under this load is a test that judges the host,
# not the code (CONTRIBUTING.md, "Testing on a loaded machine").

BUSY_LOOP = """
import os, sys
cpu, parent = int(sys.argv[1]), int(sys.argv[2])
try:
    os.sched_setaffinity(0, {cpu})
except OSError:
    pass
print("busy", flush=True)
while os.getppid() == parent:  # the session died without stopping us: stop too
    for _ in range(200_000):
        pass
"""


def pytest_addoption(parser):
    parser.addoption(
        "--load-cpus",
        action="store",
        default=None,
        metavar="N|all",
        help="run the session with N busy-loop processes (all: one per CPU of the affinity set), "
        "each pinned to a CPU, started before the first test and stopped after the last",
    )


def _load_count(value: str) -> int:
    import os

    cpus = len(os.sched_getaffinity(0))
    if value == "all":
        return cpus
    try:
        count = int(value)
    except ValueError:
        count = -1
    if not 0 <= count <= 4 * cpus:
        raise pytest.UsageError(f"--load-cpus: {value!r}: expected 'all' or a count from 0 to {4 * cpus}")
    return count


def pytest_configure(config):
    value = config.getoption("--load-cpus")
    config._busy_loops = []
    if value is None:
        return
    import os
    import subprocess
    import sys

    cpus = sorted(os.sched_getaffinity(0))
    for i in range(_load_count(value)):
        proc = subprocess.Popen(
            [sys.executable, "-c", BUSY_LOOP, str(cpus[i % len(cpus)]), str(os.getpid())],
            stdout=subprocess.PIPE,
            text=True,
        )
        config._busy_loops.append(proc)
    for proc in config._busy_loops:
        if proc.stdout.readline().strip() != "busy":
            _stop_busy_loops(config)
            raise pytest.UsageError(f"--load-cpus: busy-loop process {proc.pid} did not start")


def _stop_busy_loops(config):
    for proc in getattr(config, "_busy_loops", []):
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)
        proc.stdout.close()
    config._busy_loops = []


def pytest_report_header(config):
    loops = getattr(config, "_busy_loops", [])
    if loops:
        return f"loaded: {len(loops)} busy-loop processes (pids {', '.join(str(p.pid) for p in loops)})"
    return None


def pytest_unconfigure(config):
    _stop_busy_loops(config)
