"""The safety filter: input checks (:mod:`.inputs`) and the decision (:mod:`.safety_filter`).

The smooth mode's projection lives beside the Hamiltonian (:mod:`robustreach.projection`); loading and
system checks live in :mod:`robustreach.checkpoints`; both are re-exported here for convenience.

``load_filter(path)`` gives a checkpoint the filter its guarantee is stated for (:mod:`.loading`).

Names load on first use (PEP 562): ``from robustreach.filter import SafetyFilter`` imports the grid
filter's path only, not the discrete or time-varying filters (which need torch).
"""
from __future__ import annotations

from importlib import import_module
from typing import Any

# public name -> the module that defines it (imported on first access)
_WHERE = {
    "SafetyFilter": ".safety_filter",
    "FilterDecision": ".safety_filter",
    "FilterInputError": ".inputs",
    "InputChecker": ".inputs",
    "CheckpointError": "..checkpoints",
    "check_system": "..checkpoints",
    "closest_feasible_control": "..projection",
    "TimeVaryingSafetyController": ".time_varying",
    "DiscreteSafetyFilter": ".discrete",
    "load_filter": ".loading",
    "one_step_violations": ".invariance",
}
_SUBMODULES = ("inputs", "safety_filter", "time_varying", "discrete", "hold_margin", "loading", "invariance")


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        value = getattr(import_module(_WHERE[name], __name__), name)
        globals()[name] = value  # later accesses skip this hook
        return value
    if name in _SUBMODULES:  # ``robustreach.filter.inputs`` without importing it first, as before
        return import_module(f".{name}", __name__)
    raise AttributeError(f"module 'robustreach.filter' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_WHERE])


__all__ = ["SafetyFilter", "FilterDecision", "FilterInputError", "CheckpointError", "InputChecker",
           "closest_feasible_control", "check_system", "TimeVaryingSafetyController",
           "DiscreteSafetyFilter", "load_filter", "one_step_violations"]
