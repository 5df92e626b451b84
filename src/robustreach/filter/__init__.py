"""The safety filter: input checks (:mod:`.inputs`) and the decision (:mod:`.safety_filter`).

The smooth mode's projection lives beside the Hamiltonian (:mod:`robustreach.projection`); loading and
system checks live in :mod:`robustreach.checkpoints`; both are re-exported here for convenience.
"""
from ..checkpoints import CheckpointError, check_system
from ..projection import closest_feasible_control
from .discrete import DiscreteSafetyFilter
from .inputs import FilterInputError, InputChecker
from .safety_filter import FilterDecision, SafetyFilter
from .time_varying import TimeVaryingSafetyController

__all__ = ["SafetyFilter", "FilterDecision", "FilterInputError", "CheckpointError", "InputChecker",
           "closest_feasible_control", "check_system", "TimeVaryingSafetyController",
           "DiscreteSafetyFilter"]
