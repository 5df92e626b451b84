"""robustreach: safety assurances for systems with unknown dynamics.

Learn a control-affine ensemble of the dynamics, turn its disagreement into uncertainty bounds, solve
the robust Hamilton-Jacobi reachability problem on a grid or with a neural network, and filter a
robot's controls with the result.
"""
from __future__ import annotations

__version__ = "0.1.0"

from .hamiltonian import robust_hamiltonian  # noqa: E402


def __getattr__(name: str):
    # Lazy imports keep `import robustreach` fast for the filter on a robot.
    if name == "SafetyFilter":
        from .filter import SafetyFilter
        return SafetyFilter
    if name in ("ValueFunction", "load_value"):
        from . import value
        return getattr(value, name)
    raise AttributeError(f"module 'robustreach' has no attribute {name!r}")


__all__ = ["robust_hamiltonian", "SafetyFilter", "ValueFunction", "load_value", "__version__"]
