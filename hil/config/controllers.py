"""Controllers by name: the paper's four laws, or a user's law (docs/controllers.md).

A controller is named, everywhere a name is taken (``--controller``, a scenario's
``controllers``, a campaign's ``controller`` axis, ``hil latency-study --controllers``,
``hil compare``), by one of

- a paper's law: ``fpbsmc``, ``smc``, ``bsmc``, ``pbc``;
- ``package.module:ClassName`` (importable: installed or on ``PYTHONPATH``), or
  ``path/to/file.py:ClassName``;
- a short name that an installed package registers in the entry-point group
  ``parafoil_hil.controllers`` (``mylaw = "mypackage.laws:MyLaw"`` in its pyproject);
- the ``name`` of the scenario's ``[controller]`` table, which gives a user's law and its
  parameters::

      [controller]
      name = "pid"                        # optional; default: the law string itself
      law = "pid_feedforward:PidFeedForward"
      [controller.parameters]             # checked against the class's Parameters dataclass
      natural_frequency_rad_s = 6.0

A user's law is a :class:`hil.core.controllers.base.UserController`; it runs in the same
:class:`~hil.core.controllers.base.ControlStack` as the paper's laws, through
:class:`~hil.core.controllers.base.PluginLaw`. Every error is a :class:`ConfigError` naming the
file or option, the field and the reason.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.metadata
import importlib.util
import inspect
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ConfigDict

from hil.config.loading import ConfigError, validate
from hil.core.controllers import CONTROLLERS
from hil.core.controllers.base import ControllerSetup, PluginLaw, UserController, law_exit

BUILTIN_CONTROLLERS = tuple(CONTROLLERS)
ENTRY_POINT_GROUP = "parafoil_hil.controllers"


@dataclass(frozen=True)
class ControllerTable:
    """A scenario's ``[controller]``: a user's law, its short name and its parameters."""

    __pydantic_config__ = ConfigDict(extra="forbid", strict=True)
    law: str
    name: str | None = None
    parameters: dict[str, Any] = field(default_factory=dict)

    @property
    def label(self) -> str:
        return self.name or self.law


def is_builtin(name: str) -> bool:
    return name in CONTROLLERS


def registered_controllers() -> dict[str, str]:
    """The short names installed packages register, with what each points to."""
    return {ep.name: ep.value for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def _import_module(module: str, origin: str, where: str):
    if module.endswith(".py"):
        path = Path(module)
        if not path.is_file():
            raise ConfigError(origin, where, f"no file {module!r} for the controller {module}")
        name = f"hil_user_law_{abs(hash(str(path.resolve())))}"
        if name in sys.modules:
            return sys.modules[name]
        spec = importlib.util.spec_from_file_location(name, path)
        assert spec is not None and spec.loader is not None, "a .py file always has a loader"
        loaded = importlib.util.module_from_spec(spec)
        sys.modules[name] = loaded
        try:
            spec.loader.exec_module(loaded)
        except Exception as exc:
            del sys.modules[name]
            raise ConfigError(
                origin, where, f"importing {module} raised {type(exc).__name__}: {exc}"
            ) from None
        return loaded
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        raise ConfigError(
            origin, where, f"cannot import {module!r} ({exc}); is it installed or on PYTHONPATH?"
        ) from None
    except Exception as exc:
        raise ConfigError(origin, where, f"importing {module} raised {type(exc).__name__}: {exc}") from None


def law_class(name: str, origin: str, where: str = "controller") -> type:
    """The class a user's controller name stands for (not a paper's law); checked to be a
    :class:`UserController`."""
    target = name
    if ":" not in name:
        entry_points = registered_controllers()
        if name not in entry_points:
            known = ", ".join(BUILTIN_CONTROLLERS + tuple(sorted(entry_points)))
            raise ConfigError(
                origin,
                where,
                f"unknown controller {name!r}: not one of {known}, and not package.module:ClassName",
            )
        target = entry_points[name]
    module, _, attribute = target.partition(":")
    if not module or not attribute:
        raise ConfigError(origin, where, f"{target!r} is not package.module:ClassName")
    obj: Any = _import_module(module, origin, where)
    for part in attribute.split("."):
        if not hasattr(obj, part):
            raise ConfigError(origin, where, f"{module} has no {attribute!r}")
        obj = getattr(obj, part)
    if not inspect.isclass(obj):
        raise ConfigError(origin, where, f"{target} is not a class")
    missing = [m for m in ("step", "reset") if not callable(getattr(obj, m, None))]
    if missing:
        raise ConfigError(
            origin, where, f"{target} has no {' and no '.join(missing)} method (see docs/controllers.md)"
        )
    return obj


def law_parameters(cls: type, values: dict[str, Any], origin: str, where: str) -> object | None:
    """The law's ``Parameters`` from ``values``, validated like every config (None: it has none)."""
    schema = getattr(cls, "Parameters", None)
    if schema is None:
        if values:
            raise ConfigError(
                origin,
                where,
                f"{cls.__name__} declares no Parameters, so it takes none (got {sorted(values)})",
            )
        return None
    if not (inspect.isclass(schema) and dataclasses.is_dataclass(schema)):
        raise ConfigError(origin, where, f"{cls.__name__}.Parameters must be a dataclass")
    known = {f.name for f in dataclasses.fields(schema)}
    for key in values:
        if key not in known:
            raise ConfigError(
                origin,
                f"{where}.{key}",
                f"unknown key (not a field of {cls.__name__}.Parameters: {sorted(known)})",
            )
    try:
        return validate(origin, values, schema)
    except ConfigError as exc:
        raise ConfigError(origin, f"{where}.{exc.field}", exc.reason) from None


@dataclass(frozen=True)
class ControllerChoice:
    """What a controller name resolves to: a paper's law, or a user's class with its parameters."""

    name: str
    law: type | None = None  # None: a paper's law
    parameters: object | None = None

    @property
    def builtin(self) -> bool:
        return self.law is None

    def build(self, setup: ControllerSetup) -> PluginLaw:
        """The user's law as the stack's law (``Law(setup)`` or ``Law(setup, parameters)``)."""
        assert self.law is not None, "a paper's law is built by hil.config.scenario.build_control"
        instance: UserController
        if self.parameters is None:
            instance = self.law(setup)
        else:
            instance = self.law(setup, self.parameters)
        return PluginLaw(self.name, instance, setup)


# The setup a law is tried with when it is named: a nominal substage (diagonal Ip, 1 kHz, roll,
# pitch and yaw tracked). A law that cannot be built or reset with it is refused before any run.
TRIAL_SETUP = ControllerSetup(np.diag([30.0, 40.0, 20.0]), 0.001, np.ones(3))


def _tried(choice: ControllerChoice, origin: str, where: str) -> ControllerChoice:
    """``choice`` once its law has been built and reset: an exception there is a ConfigError."""
    try:
        law = choice.build(TRIAL_SETUP)
        law.reset()
    except BaseException as exc:  # the user's code: any exception (or its exit()) means it cannot run
        if not isinstance(exc, Exception) and not law_exit(exc):
            raise  # a Ctrl-C
        raise ConfigError(
            origin, where, f"{choice.name}: building and resetting the law raised {type(exc).__name__}: {exc}"
        ) from None
    return choice


def anchored_table(table: ControllerTable | None, base: str | Path) -> ControllerTable | None:
    """``table`` with its law :func:`anchored` at ``base``."""
    return None if table is None else dataclasses.replace(table, law=anchored(table.law, base))


def anchored(name: str, base: str | Path) -> str:
    """``name`` with a relative ``file.py:Class`` made absolute from the directory ``base`` (the
    directory of the file that names it); any other name as it is."""
    module, sep, attribute = name.partition(":")
    if not (sep and module.endswith(".py")) or Path(module).is_absolute():
        return name
    return f"{(Path(base) / module).resolve()}:{attribute}"


def resolve_controller(
    name: str, table: ControllerTable | None = None, origin: str = "--controller", where: str = ""
) -> ControllerChoice:
    """What ``name`` stands for, with a scenario's ``[controller]`` table (its name or its law).
    ``origin`` is the file or the option it came from, ``where`` its field in a file ("" for an option)."""
    if not isinstance(name, str) or not name:
        raise ConfigError(origin, where, f"a controller name must be a non-empty string (got {name!r})")
    if table is not None and table.name is not None and is_builtin(table.name):
        raise ConfigError(
            origin,
            "controller.name",
            f"{table.name!r} is a paper's law: a user's law needs a name of its own",
        )
    if is_builtin(name):
        return ControllerChoice(name)
    if table is not None and name in (table.name, table.law):
        cls = law_class(table.law, origin, "controller.law")
        parameters = law_parameters(cls, table.parameters, origin, "controller.parameters")
        return _tried(ControllerChoice(name, cls, parameters), origin, "controller.law")
    cls = law_class(name, origin, where)
    return _tried(ControllerChoice(name, cls, law_parameters(cls, {}, origin, where)), origin, where)
