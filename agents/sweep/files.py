"""The sweep's file writes, through :mod:`gym_nntrack._atomic` without the package's ``__init__``.

Every file the sweep writes (a trial's JSON, the snapshot of the config, the tables, the
figure) goes through the library's one atomic write, :mod:`gym_nntrack._atomic` (temporary file,
fsync, rename). Importing ``gym_nntrack._atomic`` the ordinary way would first run
``gym_nntrack/__init__.py``, which imports the whole core (the certification stack, scipy,
the environments: 0.6 s on an idle core, about 2 s at a load of 8). The sweep's driver needs none
of that, and it sits on the critical path before Ray places the first trial
(``docs/sweep.md``, "Measured"). :func:`atomic` therefore loads ``_atomic.py`` from the
package's directory as a module of its own; the module has no imports outside the standard
library, so it is the same code either way. A process that already imported ``gym_nntrack``
uses the package's module.
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from types import ModuleType
from typing import Any

__all__ = ["atomic", "write_json", "write_text", "save_figure"]

#: the name :func:`atomic` registers its copy of the module under (not ``gym_nntrack._atomic``,
#: so that a later ``import gym_nntrack`` still runs the package as usual)
_MODULE = "agents.sweep._core_atomic"


def atomic() -> ModuleType:
    """:mod:`gym_nntrack._atomic`, without running ``gym_nntrack/__init__.py`` when not yet imported."""
    for name in ("gym_nntrack._atomic", _MODULE):
        if name in sys.modules:
            return sys.modules[name]
    package = importlib.util.find_spec("gym_nntrack")  # a top-level find_spec runs no __init__
    if package is None or not package.submodule_search_locations:
        raise ImportError("gym_nntrack is not installed")
    path = os.path.join(list(package.submodule_search_locations)[0], "_atomic.py")
    spec = importlib.util.spec_from_file_location(_MODULE, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[_MODULE] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[_MODULE]
        raise
    return module


def write_text(path: str, text: str) -> None:
    """Write ``text`` atomically (:func:`gym_nntrack._atomic.write_text`)."""
    atomic().write_text(path, text)


def write_json(path: str, obj: Any) -> None:
    """Write ``obj`` as indented JSON atomically; numpy arrays and scalars become lists and numbers."""
    write_text(path, json.dumps(obj, indent=1, default=_jsonable))


def save_figure(fig: Any, path: str, **kwargs: Any) -> str:
    """``fig.savefig`` atomically (:func:`gym_nntrack._atomic.save_figure`); the path written."""
    return str(atomic().save_figure(fig, path, **kwargs))


def _jsonable(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
