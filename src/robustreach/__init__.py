"""robustreach: safety assurances for systems with unknown dynamics.

Learn a control-affine ensemble of the dynamics, turn its disagreement into uncertainty bounds, solve
the robust Hamilton-Jacobi reachability problem on a grid or with a neural network, and filter a
robot's controls with the result.

``import robustreach`` imports nothing heavy: the names below load on first use, so a robot's start-up
(``from robustreach import SafetyFilter``) pays only for the filter, and the CLI only for its command.
"""
from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

# public name -> the module that defines it (imported on first access)
_LAZY = {
    "SafetyFilter": "filter",
    "ValueFunction": "value",
    "LiftedValue": "value",
    "load_value": "checkpoints",
    "CheckpointError": "checkpoints",
    "robust_hamiltonian": "hamiltonian",
    "UserError": "errors",
    "ConfigError": "errors",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value  # later accesses skip this hook
        return value
    raise AttributeError(f"module 'robustreach' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_LAZY])


__all__ = [*_LAZY, "__version__"]
