"""Resolve a user's ``package.module:attribute`` path: the one place robustreach imports user code by name."""
from __future__ import annotations

import importlib
from typing import Any


def resolve(path: str, what: str, error: type[Exception]) -> Any:
    """The object at ``package.module:attr.sub``; ``error`` (naming ``what``) if it does not import or resolve.

    A user module may raise anything while importing; that is reported as the user's error, not a crash.
    """
    module_name, sep, attr = path.partition(":")
    if not sep or not module_name or not attr:
        raise error(f"{what} {path!r} is not an import path of the form package.module:name")
    try:
        obj: Any = importlib.import_module(module_name)
        for part in attr.split("."):
            obj = getattr(obj, part)
    except Exception as err:  # noqa: BLE001  (a user module may raise anything at import)
        raise error(f"{what} {path!r} does not import: {type(err).__name__}: {err}") from err
    return obj


__all__ = ["resolve"]
