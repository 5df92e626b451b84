"""The reference grid solver: grid, upwind derivatives, Lax-Friedrichs, TVD-RK, BRT solve, grid values."""
from .grid import Grid
from .settings import PRESETS, SolverSettings
from .solver import GridSolution, solve_brt


def __getattr__(name: str):
    # GridValue pulls in the ValueFunction machinery; import it only when asked for.
    if name == "GridValue":
        from .value import GridValue
        return GridValue
    raise AttributeError(f"module 'robustreach.grid' has no attribute {name!r}")


__all__ = ["Grid", "SolverSettings", "PRESETS", "GridSolution", "solve_brt", "GridValue"]
