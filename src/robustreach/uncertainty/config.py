"""The ``model:`` config section: which bounds a solver gets. A plain dataclass in a module with no
type-checking imports, so a parser (``--help``) can build it without torch."""
from __future__ import annotations

from dataclasses import dataclass

from ..errors import ConfigError
from .registry import check_kind_name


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
        floor_rule: calibrated: ``fixed`` (``floor_fraction``) or ``width`` (the share chosen on half of
            the calibration samples for the narrowest mean bound; ``kappa`` from the other half).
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
    floor_rule: str = "fixed"

    def __post_init__(self) -> None:
        check_kind_name(self.kind)  # by name only: the kinds' modules import torch, and --help builds this
        for key in ("coverage", "level"):
            if not 0 < getattr(self, key) < 1:
                raise ConfigError(f"model.{key} must lie strictly between 0 and 1, got {getattr(self, key)}")
        if self.floor_fraction < 0:
            raise ConfigError(f"model.floor_fraction must be >= 0, got {self.floor_fraction}")
        if self.floor_rule not in ("fixed", "width"):  # calibrated.FLOOR_RULES (that module imports torch)
            raise ConfigError(f"model.floor_rule must be 'fixed' or 'width', got {self.floor_rule!r}")


__all__ = ["BoundsConfig"]
