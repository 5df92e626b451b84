"""Uncertainty stage: the UncertainModel solvers consume and the builders of its bounds."""
from .bounds import conformal_bounds, conformal_quantile, ensemble_bounds, mean_dynamics, partial_game
from .build import BoundsConfig, build_uncertain_model
from .coverage import CoverageReport, coverage_report
from .model import ModelFields, UncertainModel, system_model

__all__ = ["ModelFields", "UncertainModel", "system_model", "ensemble_bounds", "mean_dynamics",
           "conformal_bounds", "conformal_quantile", "partial_game", "BoundsConfig", "build_uncertain_model", "CoverageReport", "coverage_report"]
