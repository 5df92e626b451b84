"""The paper's bound kinds, registered: truth, ours, mean, conformal (B2), partial (B3)."""
from __future__ import annotations

import torch

from ..errors import ConfigError
from ..systems.base import ControlAffineSystem
from .bounds import conformal_bounds, ensemble_bounds, mean_dynamics, partial_game
from .kinematic import has_known_dynamics
from .model import UncertainModel, system_model
from .registry import learned_kinds, register_bounds


@register_bounds("truth", learned=False, help="the system's own dynamics, no uncertainty")
def build_truth(system: ControlAffineSystem, cfg, ensemble) -> UncertainModel:
    """Ground truth; refused for a declared system, whose dynamics are unknown by definition."""
    if not has_known_dynamics(system):
        usable = ", ".join(k for k in learned_kinds() if k != "conformal")
        raise ConfigError(f"bounds kind 'truth' needs the system's own dynamics, and system {system.name!r} is "
                          f"declared with unknown dynamics: use a learned kind ({usable})")
    return system_model(system)


@register_bounds("ours", help="ensemble mean; bounds alpha/gamma x the ensemble std")
def build_ours(system: ControlAffineSystem, cfg, ensemble) -> UncertainModel:
    return ensemble_bounds(ensemble, system.controls, system.domain, cfg.alpha, cfg.gamma)


@register_bounds("mean", help="ensemble mean, no bounds (B1)")
def build_mean(system: ControlAffineSystem, cfg, ensemble) -> UncertainModel:
    return mean_dynamics(ensemble, system.controls, system.domain)


@register_bounds("conformal", help="ensemble mean; constant split-conformal bounds from the true plant (B2, "
                                   "simulation only)")
def build_conformal(system: ControlAffineSystem, cfg, ensemble) -> UncertainModel:
    gen = torch.Generator().manual_seed(cfg.seed)
    return conformal_bounds(ensemble, system, system.domain.sample(cfg.calibration_samples, gen), cfg.coverage)


@register_bounds("partial", help="ours with d2 u replaced by a control-independent d3 (B3)")
def build_partial(system: ControlAffineSystem, cfg, ensemble) -> UncertainModel:
    return partial_game(build_ours(system, cfg, ensemble))
