"""Loading and checking of TOML data files (scenarios, parameter sets, vehicles) in one place.

Every error names the file, the field and the reason (:class:`ConfigError`). A file may say
``extends = "other.toml"`` (a path relative to itself): the other file is loaded first and this one
is merged into it table by table (a table whose ``kind`` differs replaces the base's),
so e.g. the four IV-B2 fault scenarios share one base.
"""

from __future__ import annotations

import functools
import json
import tomllib
from pathlib import Path
from typing import Any, TypeVar

from pydantic import TypeAdapter, ValidationError
from pydantic_core import ErrorDetails

T = TypeVar("T")

PACKAGE_DIR = Path(__file__).resolve().parents[1]
"""The ``hil`` package folder, whose data folders hold the TOML files: ``scenarios/``, ``params/``,
``vehicles/`` and ``campaigns/``."""


class ConfigError(ValueError):
    """A data file is wrong: which file, which field, why."""

    def __init__(self, path: Path | str, field: str, reason: str) -> None:
        self.path, self.field, self.reason = str(path), field, reason
        super().__init__(f"{path}: field '{field}': {reason}")


def _merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in override.items():
        base_value = merged.get(key)
        # A table of another ``kind`` (e.g. a chirp over a sinusoid reference) replaces its base.
        if (
            isinstance(value, dict)
            and isinstance(base_value, dict)
            and base_value.get("kind") == value.get("kind")
        ):
            merged[key] = _merge(base_value, value)
        else:
            merged[key] = value
    return merged


def read_toml(path: Path, _chain: tuple[Path, ...] = ()) -> dict[str, Any]:
    """Read a TOML file, resolving ``extends`` chains (cycles are an error)."""
    path = Path(path)
    if path.resolve() in _chain:
        raise ConfigError(path, "extends", "circular 'extends' chain")
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(path, "<file>", "file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "<syntax>", f"not valid TOML: {exc}") from None
    parent = data.pop("extends", None)
    if parent is None:
        return data
    if not isinstance(parent, str):
        raise ConfigError(path, "extends", "must be a file name (string)")
    base = read_toml(path.parent / parent, _chain + (path.resolve(),))
    return _merge(base, data)


def _describe(error: ErrorDetails) -> tuple[str, str]:
    location = ".".join(str(part) for part in error["loc"]) or "<top>"
    kind, message = error["type"], error["msg"]
    if kind in ("extra_forbidden", "unexpected_keyword_argument"):
        message = "unknown key (not part of the schema; check the spelling)"
    elif kind == "missing":
        message = "required field is missing"
    elif "input" in error and kind not in ("missing",):
        shown = repr(error["input"])
        message = f"{message} (got {shown if len(shown) <= 80 else shown[:77] + '...'})"
    return location, message


@functools.cache
def _adapter(schema: type) -> TypeAdapter[Any]:
    """One adapter per schema: building one costs ~4 ms (pydantic compiles the schema), and a
    campaign batch of 128 runs loaded its parameter set 256 times (1 s of its 1.7 s)."""
    return TypeAdapter(schema)


def validate(path: Path | str, data: Any, schema: type[T]) -> T:
    """Validate ``data`` against ``schema``; the first problem becomes a :class:`ConfigError`."""
    try:
        # JSON mode: strict typing (no "1.5" for a float) while tables may fill dataclasses.
        # (``schema`` through a plain ``type``: mypy does not see ``type[T]`` as Hashable, the
        # cache's argument type; python/mypy#11470)
        plain: type = schema
        adapter: TypeAdapter[T] = _adapter(plain)
        return adapter.validate_json(json.dumps(data, default=str))
    except ValidationError as exc:
        errors = exc.errors()
        field, reason = _describe(errors[0])
        if len(errors) > 1:
            others = "; ".join("{}: {}".format(*_describe(e)) for e in errors[1:4])
            reason = f"{reason} (also: {others})"
        raise ConfigError(path, field, reason) from None
    except ValueError as exc:  # raised by a __post_init__ cross-field check
        raise ConfigError(path, "<consistency>", str(exc)) from None


def data_file(name_or_path: str | Path, directory: Path) -> Path:
    """``directory/NAME.toml`` for a bare name, or the path itself when it names a ``.toml`` file."""
    path = Path(name_or_path)
    return path if path.suffix == ".toml" else directory / f"{name_or_path}.toml"


def load(path: Path | str, schema: type[T]) -> T:
    """Read, merge and validate one data file."""
    return validate(path, read_toml(Path(path)), schema)
