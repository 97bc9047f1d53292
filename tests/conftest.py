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
