"""Build the uncertain model a config asks for: truth, ours, mean, conformal or partial."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

from ..systems.base import ControlAffineSystem
from .bounds import conformal_bounds, ensemble_bounds, mean_dynamics, partial_game
from .model import UncertainModel, system_model

BoundsKind = Literal["truth", "ours", "mean", "conformal", "partial"]


@dataclass
class BoundsConfig:
    """Which dynamics and bounds a solver gets.

    Args:
        kind: ``truth`` (the system's own dynamics, no uncertainty), ``ours`` (ensemble mean, bounds
            ``alpha``/``gamma`` x ensemble std), ``mean`` (ensemble mean, no bounds), ``conformal``
            (ensemble mean, split-conformal constant bounds from the true plant: simulation only),
            ``partial`` (ours with ``d2 u`` replaced by a control-independent ``d3``).
        ensemble: path of the ensemble checkpoint (all kinds but ``truth``).
        alpha, gamma: multiples of the ensemble std for ``D1``, ``D2``.
        coverage: conformal coverage level.
        calibration_samples: conformal calibration states, drawn uniformly from the domain.
        seed: seeds the calibration states.
    """

    kind: BoundsKind = "ours"
    ensemble: str | None = "checkpoints/pendulum/ensemble.ckpt"
    alpha: float = 3.0
    gamma: float = 3.0
    coverage: float = 0.95
    calibration_samples: int = 5000
    seed: int = 0


def build_uncertain_model(system: ControlAffineSystem, cfg: BoundsConfig, ensemble=None) -> UncertainModel:
    """The :class:`UncertainModel` for ``cfg`` on ``system`` (``ensemble``: an already loaded one)."""
    if cfg.kind == "truth":
        return system_model(system)
    if ensemble is None:
        if not cfg.ensemble:
            raise ValueError(f"bounds kind {cfg.kind!r} needs an ensemble checkpoint (set model.ensemble)")
        from ..ensemble import load_ensemble
        ensemble = load_ensemble(cfg.ensemble)
    if ensemble.state_dim != system.state_dim or ensemble.control_dim != system.control_dim:
        raise ValueError(f"ensemble {cfg.ensemble} has {ensemble.state_dim} states / {ensemble.control_dim} controls; "
                         f"system {system.name} has {system.state_dim} / {system.control_dim}")
    if cfg.kind == "mean":
        return mean_dynamics(ensemble, system.controls, system.domain)
    if cfg.kind == "conformal":
        gen = torch.Generator().manual_seed(cfg.seed)
        return conformal_bounds(ensemble, system, system.domain.sample(cfg.calibration_samples, gen), cfg.coverage)
    ours = ensemble_bounds(ensemble, system.controls, system.domain, cfg.alpha, cfg.gamma)
    return partial_game(ours) if cfg.kind == "partial" else ours
