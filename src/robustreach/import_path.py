"""Resolve a user's ``package.module:attribute`` path: the one place robustreach imports user code by name."""
from __future__ import annotations

import importlib
import os
import sys
from typing import Any


def import_module(module_name: str):
    """Import a module; if it is not found, look in the current folder too (console scripts omit it from
    ``sys.path``, so ``robustreach ... my_robots:RailCart`` would otherwise not find ``./my_robots.py``)."""
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        here = os.getcwd()
        if err.name != module_name.split(".")[0] or here in sys.path or "" in sys.path:
            raise
        sys.path.append(here)
        return importlib.import_module(module_name)


def resolve(path: str, what: str, error: type[Exception]) -> Any:
    """The object at ``package.module:attr.sub``; ``error`` (naming ``what``) if it does not import or resolve.

    A user module may raise anything while importing; that is reported as the user's error, not a crash.
    """
    module_name, sep, attr = path.partition(":")
    if not sep or not module_name or not attr:
        raise error(f"{what} {path!r} is not an import path of the form package.module:name")
    try:
        obj: Any = import_module(module_name)
        for part in attr.split("."):
            obj = getattr(obj, part)
    except Exception as err:  # noqa: BLE001  (a user module may raise anything at import)
        raise error(f"{what} {path!r} does not import: {type(err).__name__}: {err}") from err
    return obj


__all__ = ["import_module", "resolve"]
