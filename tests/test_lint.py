"""The linter, the formatter, the type checker and the size limits are part of the test suite."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = (
    "hil",
    "plant_server",
    "controller_client",
    "servo_bridge",
    "recorder",
    "netem_proxy",
    "host_check",
)
MAX_PARAMETERS = 12  # a function's parameters; more means a record wants to exist
MAX_KERNEL_PARAMETERS = 25  # a compiled (numba) kernel's: it cannot take an object


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, cwd=ROOT)


def test_ruff_finds_nothing():
    """ruff check, with the complexity limit (C901, 25) and unused-noqa (RUF100) rules."""
    out = run("ruff", "check", str(ROOT))
    assert out.returncode == 0, out.stdout + out.stderr


def test_the_code_is_formatted():
    out = run("ruff", "format", "--check", str(ROOT))
    assert out.returncode == 0, out.stdout + out.stderr


@pytest.mark.timeout(900)
def test_mypy_finds_nothing_in_the_library():
    """mypy over hil/, the core strictly ([tool.mypy] in pyproject.toml)."""
    out = run("mypy", "hil")
    assert out.returncode == 0, out.stdout + out.stderr


def _is_kernel(node: ast.FunctionDef) -> bool:
    for decorator in node.decorator_list:
        target = decorator.func if isinstance(decorator, ast.Call) else decorator
        if isinstance(target, ast.Name) and target.id in ("njit", "jit"):
            return True
    return False


def parameter_counts() -> list[tuple[str, int, bool]]:
    """(place, number of parameters, compiled kernel?) of every function in the packages."""
    out = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    a = node.args
                    names = [*a.posonlyargs, *a.args, *a.kwonlyargs]
                    count = len([n for n in names if n.arg not in ("self", "cls")])
                    place = f"{path.relative_to(ROOT)}:{node.lineno} {node.name}"
                    out.append((place, count, _is_kernel(node)))
    return out


def test_no_function_takes_too_many_parameters():
    counts = parameter_counts()
    assert any(kernel for _, _, kernel in counts)  # the checker sees the kernels
    too_many = [
        (place, n) for place, n, kernel in counts if n > (MAX_KERNEL_PARAMETERS if kernel else MAX_PARAMETERS)
    ]
    assert too_many == []
