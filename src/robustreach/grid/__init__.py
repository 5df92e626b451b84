"""The reference grid solver: grid, upwind derivatives, Lax-Friedrichs, TVD-RK, BRT solve, grid values.

Names load on first use (PEP 562), so ``robustreach.grid.settings`` can describe a command's options
without importing torch or the solver.
"""
from __future__ import annotations

from importlib import import_module
from typing import Any

_WHERE = {
    "Grid": ".grid",
    "SolverSettings": ".settings",
    "PRESETS": ".settings",
    "GridSolution": ".solver",
    "solve_brt": ".solver",
    "GridValue": ".value",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        value = getattr(import_module(_WHERE[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'robustreach.grid' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + list(_WHERE))


__all__ = ["Grid", "SolverSettings", "PRESETS", "GridSolution", "solve_brt", "GridValue"]
