"""Loading and checking of TOML data files (scenarios, parameter sets, vehicles) in one place.

Every error names the file, the field and the reason (:class:`ConfigError`). A file may say
``extends = "other.toml"`` (a path relative to itself): the other file is loaded first and this one
is merged into it table by table (a table whose ``kind`` differs replaces the base's),
so e.g. the four IV-B2 fault scenarios share one base.
"""

from __future__ import annotations

import functools
import json
import math
import os
import tempfile
import tomllib
from pathlib import Path
from typing import Any, TypeVar

from pydantic import TypeAdapter, ValidationError
from pydantic_core import ErrorDetails

from hil.config.limits import MAX_EXTENDS_DEPTH, MAX_FILE_BYTES

T = TypeVar("T")

PACKAGE_DIR = Path(__file__).resolve().parents[1]
"""The ``hil`` package folder, whose data folders hold the TOML files: ``scenarios/``, ``params/``,
``vehicles/`` and ``campaigns/``."""


class ConfigError(ValueError):
    """A data file is wrong: which file, which field, why."""

    def __init__(self, path: Path | str, field: str, reason: str) -> None:
        self.path, self.field, self.reason = str(path), field, reason
        super().__init__(f"{path}: field '{field}': {reason}" if field else f"{path}: {reason}")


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


def _parse(path: Path) -> dict[str, Any]:
    """One file's TOML table; every way a file can be unreadable is a :class:`ConfigError`."""
    try:
        if path.is_dir():
            raise ConfigError(path, "<file>", "is a directory, not a TOML file")
        if path.exists() and not path.is_file():  # a FIFO or a device: reading it could block for ever
            raise ConfigError(path, "<file>", "is not a regular file (a pipe or a device?), not a TOML file")
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise ConfigError(path, "<file>", f"{size:,} bytes; a data file has at most {MAX_FILE_BYTES:,}")
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(path, "<file>", "file not found") from None
    except OSError as exc:
        raise ConfigError(path, "<file>", f"cannot read: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            path, "<file>", f"not UTF-8 text (byte {exc.start}: {raw[exc.start : exc.start + 1]!r})"
        ) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "<syntax>", f"not valid TOML: {exc}") from None
    except RecursionError:
        raise ConfigError(path, "<syntax>", "arrays or tables nested too deeply") from None


def read_toml(path: Path, _chain: tuple[Path, ...] = ()) -> dict[str, Any]:
    """Read a TOML file, resolving ``extends`` chains (at most :data:`MAX_EXTENDS_DEPTH` files).

    An ``extends`` that names the file itself, a cycle, a directory or a missing file is an error
    of the file that says ``extends``, naming its target."""
    path = Path(path)
    data = _parse(path)
    parent = data.pop("extends", None)
    if parent is None:
        return data
    if not isinstance(parent, str) or not parent.strip():
        raise ConfigError(path, "extends", "must be the name of another TOML file (a non-empty string)")
    target = path.parent / parent
    chain = (*_chain, path.resolve())
    if target.resolve() in chain:
        what = "the file itself" if target.resolve() == path.resolve() else "a file that extends it"
        raise ConfigError(path, "extends", f"{parent!r} is {what} (circular 'extends' chain)")
    if target.is_dir():
        raise ConfigError(path, "extends", f"{parent!r} is a directory, not a TOML file")
    if not target.exists():
        raise ConfigError(path, "extends", f"{parent!r}: file not found ({target})")
    if len(chain) >= MAX_EXTENDS_DEPTH:
        raise ConfigError(path, "extends", f"the 'extends' chain is longer than {MAX_EXTENDS_DEPTH} files")
    base = read_toml(target, chain)
    return _merge(base, data)


def _non_finite(data: Any, where: str = "") -> tuple[str, float] | None:
    """The first non-finite float in ``data`` (TOML's ``inf`` and ``nan``), with its dotted path."""
    if isinstance(data, float) and not math.isfinite(data):
        return where or "<top>", data
    items = data.items() if isinstance(data, dict) else enumerate(data) if isinstance(data, list) else ()
    for key, value in items:
        found = _non_finite(value, f"{where}.{key}" if where else str(key))
        if found:
            return found
    return None


class FieldError(ValueError):
    """A cross-field check of a schema's ``__post_init__`` that names its field (relative to the
    table it checks); :func:`validate` reports it as that field of the file."""

    def __init__(self, field: str, reason: str) -> None:
        self.field, self.reason = field, reason
        super().__init__(reason)


def output_problem(path: str | Path, directory: bool = False) -> str | None:
    """Why ``path`` cannot be written as an output file (or, with ``directory``, created as an
    output directory), or ``None``. Nothing is left behind: the nearest existing ancestor must be a
    directory in which a probe directory can be made (and is removed at once)."""
    target = Path(path)
    if target.exists() and target.is_dir() != directory:
        return f"{path} is {'a file, not a directory' if directory else 'a directory'}"
    if target.exists():
        return None if os.access(target, os.W_OK) else f"{path} is not writable"
    parent = next((p for p in target.parents if p.exists()), Path("."))
    if not parent.is_dir():
        return f"{parent} is a file, not a directory (so {path} cannot be made)"
    try:  # a probe, removed at once: permissions, a read-only or special file system, a full quota
        os.rmdir(tempfile.mkdtemp(prefix=".hil-write-test-", dir=parent))
    except OSError as exc:
        return f"cannot write in {parent}: {exc.strerror or exc}"
    return None


class OptionError(ValueError):
    """A command-line option is wrong: which option, why (``hil`` prints it as one line, exit 2)."""

    def __init__(self, option: str, reason: str) -> None:
        self.option, self.reason = option, reason
        super().__init__(reason if reason.startswith(option) else f"{option}: {reason}")


def _describe(error: ErrorDetails) -> tuple[str, str]:
    location = ".".join(str(part) for part in error["loc"]) or "<top>"
    kind, message = error["type"], error["msg"]
    cause = error.get("ctx", {}).get("error")
    if isinstance(cause, FieldError):  # a __post_init__ check that names its field
        return (f"{location}.{cause.field}" if error["loc"] else cause.field), cause.reason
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
    """Validate ``data`` against ``schema``; the first problem becomes a :class:`ConfigError`.

    A non-finite number (TOML's ``inf``, ``nan``) is refused in every field of every file: no
    duration, gain, limit or noise level here means anything when infinite."""
    found = _non_finite(data)
    if found:
        raise ConfigError(path, found[0], f"must be a finite number (got {found[1]})")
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
    except RecursionError:
        raise ConfigError(path, "<top>", "nested too deeply") from None


def data_file(name_or_path: str | Path, directory: Path) -> Path:
    """``directory/NAME.toml`` for a bare name, or the path itself when it names a ``.toml`` file."""
    path = Path(name_or_path)
    return path if path.suffix == ".toml" else directory / f"{name_or_path}.toml"


def load(path: Path | str, schema: type[T]) -> T:
    """Read, merge and validate one data file."""
    return validate(path, read_toml(Path(path)), schema)
