import numpy as np
import pytest

from hil.parafoil.params import load_parameter_set


@pytest.fixture(scope="session")
def heavy_inertia() -> np.ndarray:
    return load_parameter_set("heavy").effective_parafoil_inertia()


@pytest.fixture
def full_inertia() -> np.ndarray:
    """A non-diagonal, positive-definite inertia: checks that nothing assumes a diagonal Ip."""
    return np.array([[1.4e5, 2.0e3, -1.5e3], [2.0e3, 1.1e4, 8.0e2], [-1.5e3, 8.0e2, 3.9e4]])
