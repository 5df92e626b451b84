"""What each ``robustreach`` subcommand does: one module a command; :mod:`robustreach.cli` builds the
parser from :data:`REGISTRY`."""
from __future__ import annotations

from . import collect, coverage, fit_ensemble, fit_value, reproduce, solve_grid  # noqa: F401  (registration)
from .registry import REGISTRY, CommandSpec, command

__all__ = ["REGISTRY", "CommandSpec", "command"]
