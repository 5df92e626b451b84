"""True plants and analytic models (stage 1 of the data flow)."""
from .base import ControlAffineSystem, ControlBox, StateDomain
from .pendulum import InvertedPendulum
from .vehicles import Dubins3D, PayloadTurtleBot
from .double_integrator import DoubleIntegrator

SYSTEMS: dict[str, type[ControlAffineSystem]] = {
    "inverted_pendulum": InvertedPendulum,
    "dubins3d": Dubins3D,
    "payload_turtlebot": PayloadTurtleBot,
    "double_integrator": DoubleIntegrator,
}


def make_system(name: str, **params: float) -> ControlAffineSystem:
    """Build a registered system by name, e.g. ``make_system("inverted_pendulum", max_torque=0.3)``."""
    if name not in SYSTEMS:
        raise ValueError(f"unknown system {name!r}; known: {sorted(SYSTEMS)}")
    return SYSTEMS[name](**params)


__all__ = ["ControlAffineSystem", "ControlBox", "StateDomain", "InvertedPendulum", "Dubins3D",
           "PayloadTurtleBot", "DoubleIntegrator", "SYSTEMS", "make_system"]
