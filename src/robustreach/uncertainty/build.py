"""Build the uncertain model a config asks for, by kind, through the bound registry.

Module-level imports are light (a config can be parsed without torch); the kinds' modules load when a
kind is validated or built.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from ..errors import ConfigError
from . import registry
from .registry import BoundsKind

if TYPE_CHECKING:
    from ..systems.base import ControlAffineSystem
    from .model import UncertainModel


def _register_kinds() -> None:
    """Import the modules that register bound kinds: a new kind's module is added here (one line)."""
    from . import kinds  # noqa: F401  (registration: the paper's kinds)
    from . import calibrated  # noqa: F401


def known_kinds() -> list[str]:
    """Every registered bound kind, in registration order."""
    _register_kinds()
    return registry.known_kinds()


def learned_kinds() -> list[str]:
    """The kinds that come from an ensemble (all but ``truth``): e.g. a study's methods."""
    _register_kinds()
    return registry.learned_kinds()


def bounds_kind(name: str) -> BoundsKind:
    """The registered kind ``name``; a ``ValueError`` listing the known kinds otherwise."""
    _register_kinds()
    return registry.bounds_kind(name)


@dataclass
class BoundsConfig:
    """Which dynamics and bounds a solver gets.

    Args:
        kind: a registered bound kind (:func:`robustreach.uncertainty.registry.known_kinds`): ``truth`` (the
            system's own dynamics, no uncertainty), ``ours`` (ensemble mean, bounds ``alpha``/``gamma`` x
            ensemble std), ``mean`` (ensemble mean, no bounds), ``conformal`` (ensemble mean,
            split-conformal constant bounds from the true plant: simulation only), ``partial`` (ours
            with ``d2 u`` replaced by a control-independent ``d3``), ``calibrated`` (the ensemble std x
            split-conformal multipliers from held-out samples).
        ensemble: path of the ensemble checkpoint (all kinds but ``truth``).
        alpha, gamma: multiples of the ensemble std for ``D1``, ``D2`` (ours, partial).
        coverage: conformal coverage level.
        calibration_samples: conformal calibration states, drawn uniformly from the domain.
        seed: seeds the conformal calibration states and the calibrated floor's sample states.
        level: calibrated coverage level ``1 - eps``.
        calibration_data: calibrated: held-out dataset file; ``None`` takes the ensemble checkpoint's
            calibration split (an ensemble fitted from a file with a calibration fraction).
        training_data: calibrated: the ensemble's training file, to refuse overlapping calibration data
            when the checkpoint does not record it.
        joint: calibrated: cover all learned components at once at ``level`` (union bound) instead of
            each at ``level``.
        floor_fraction: calibrated: ``floor_j`` as a share of the median ensemble spread.
    """

    kind: str = "ours"
    ensemble: str | None = "checkpoints/pendulum/ensemble.ckpt"
    alpha: float = 3.0
    gamma: float = 3.0
    coverage: float = 0.95
    calibration_samples: int = 5000
    seed: int = 0
    level: float = 0.99
    calibration_data: str | None = None
    training_data: str | None = None
    joint: bool = False
    floor_fraction: float = 0.1

    def __post_init__(self) -> None:
        bounds_kind(self.kind)  # a clear error listing the known kinds
        for key in ("coverage", "level"):
            if not 0 < getattr(self, key) < 1:
                raise ConfigError(f"model.{key} must lie strictly between 0 and 1, got {getattr(self, key)}")
        if self.floor_fraction < 0:
            raise ConfigError(f"model.floor_fraction must be >= 0, got {self.floor_fraction}")


def build_uncertain_model(system: ControlAffineSystem, cfg: BoundsConfig, ensemble=None) -> UncertainModel:
    """The :class:`UncertainModel` for ``cfg`` on ``system`` (``ensemble``: an already loaded one).

    Every learned kind gets the system's kinematic rows (``xdot_i = x_j``) imposed exactly.
    """
    kind = bounds_kind(cfg.kind)
    if not kind.learned:
        return kind.builder(system, cfg, None)
    if ensemble is None:
        if not cfg.ensemble:
            raise ValueError(f"bounds kind {cfg.kind!r} needs an ensemble checkpoint (set model.ensemble)")
        from ..ensemble import load_ensemble
        ensemble = load_ensemble(cfg.ensemble)
    if ensemble.state_dim != system.state_dim or ensemble.control_dim != system.control_dim:
        raise ValueError(f"ensemble {cfg.ensemble} has {ensemble.state_dim} states / {ensemble.control_dim} controls; "
                         f"system {system.name} has {system.state_dim} / {system.control_dim}")
    from .kinematic import with_kinematic_rows
    return with_kinematic_rows(kind.builder(system, cfg, ensemble), system)


__all__ = ["BoundsConfig", "build_uncertain_model", "known_kinds", "learned_kinds", "bounds_kind"]
