"""The one interface every consumer of a solved value function uses, whatever solver produced it.

Loading and saving checkpoints lives one layer up, in :mod:`robustreach.checkpoints`.
"""
from .base import PointQuery, ValueFunction
from .lifted import LiftedValue

__all__ = ["PointQuery", "ValueFunction", "LiftedValue"]
