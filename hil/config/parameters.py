"""The named parameter sets (``hil/params/*.toml``): loading and checking by name or path, cached
per file version, and the trim state of the 9-DOF model for a named set, cached per process.
The schema is :class:`hil.core.parafoil.params.ParameterSet` (frames and units there).
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from hil.config.loading import PACKAGE_DIR, data_file, load
from hil.core.parafoil.params import ParameterSet
from hil.core.plants.nine_dof import NineDofModel, NineDofOptions, find_trim

PARAMS_DIR = PACKAGE_DIR / "params"


def load_parameter_set(name_or_path: str | Path) -> ParameterSet:
    """Load ``hil/params/NAME.toml`` or a path to a parameter-set file (read again when the file
    changes; a batch of 128 runs asks for it 256 times)."""
    path = data_file(name_or_path, PARAMS_DIR)
    try:
        stamp = path.stat().st_mtime_ns
    except OSError:
        return load(path, ParameterSet)  # the loader's own clear error for a missing file
    return _load_parameter_set(str(path), stamp)


@functools.lru_cache(maxsize=32)
def _load_parameter_set(path: str, mtime_ns: int) -> ParameterSet:
    return load(path, ParameterSet)


_TRIMS: dict[str, np.ndarray] = {}


def trim_state(
    parameter_set: str, options: NineDofOptions | None = None, settle_s: float = 300.0
) -> np.ndarray:
    """:func:`find_trim` for a named parameter set, cached per process (key: set, options, time)."""
    options = options or NineDofOptions()
    key = repr((parameter_set, options, settle_s))
    if key not in _TRIMS:
        _TRIMS[key] = find_trim(NineDofModel(load_parameter_set(parameter_set), options), settle_s=settle_s)
    return _TRIMS[key].copy()
