"""Uncertainty stage: the UncertainModel solvers consume and the builders of its bounds.

Names load on first use, so ``robustreach.uncertainty.build.BoundsConfig`` (a config class) can be
imported without torch.
"""
from __future__ import annotations

from importlib import import_module
from typing import Any

_EXPORTS = {
    "ModelFields": "model", "UncertainModel": "model", "system_model": "model",
    "ensemble_bounds": "bounds", "mean_dynamics": "bounds", "conformal_bounds": "bounds",
    "conformal_quantile": "bounds", "partial_game": "bounds",
    "calibrated_bounds": "calibrated", "CalibrationRecord": "calibrated", "spread_floor": "calibrated",
    "calibration_scores": "calibrated",
    "held_out_data": "heldout", "check_disjoint": "heldout", "CalibrationOverlapError": "heldout",
    "with_kinematic_rows": "kinematic",
    "BoundsConfig": "config", "build_uncertain_model": "build",
    "register_bounds": "registry", "known_kinds": "build", "learned_kinds": "build", "bounds_kind": "build",
    "CoverageReport": "coverage", "coverage_report": "coverage", "coverage_table": "coverage",
    "format_coverage_table": "coverage",
}


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = sorted(_EXPORTS)
