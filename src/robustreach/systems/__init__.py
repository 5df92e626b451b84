"""True plants and analytic models (stage 1 of the data flow), declared systems and the system registry.

A new built-in system is one file plus one ``register_system`` line below.
"""
from .base import ControlAffineSystem, ControlBox, FailureSetSystem, StateDomain
from .declared import DeclaredSystem, UnknownDynamicsError
from .double_integrator import DoubleIntegrator
from .failure import Ball, Bound, ChainHeight, FailureSet
from .pendulum import InvertedPendulum
from .registry import SYSTEMS, import_system_class, make_system, rebuild_system, register_system, system_from_config
from .vehicles import Dubins3D, PayloadTurtleBot

register_system("inverted_pendulum", InvertedPendulum)
register_system("dubins3d", Dubins3D)
register_system("payload_turtlebot", PayloadTurtleBot)
register_system("double_integrator", DoubleIntegrator)

__all__ = ["ControlAffineSystem", "ControlBox", "StateDomain", "FailureSetSystem", "FailureSet", "Bound", "Ball", "ChainHeight",
           "DeclaredSystem", "UnknownDynamicsError", "InvertedPendulum", "Dubins3D", "PayloadTurtleBot",
           "DoubleIntegrator", "SYSTEMS", "register_system", "make_system", "system_from_config", "rebuild_system",
           "import_system_class"]
