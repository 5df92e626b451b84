"""Build the uncertain model a config asks for, by kind, through the bound registry.

Module-level imports are light (a config can be parsed without torch); the kinds' modules load when a
kind is validated or built.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from . import registry
from .config import BoundsConfig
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


# The kinds whose fields the ensemble and the bounds config alone determine: a checkpoint can rebuild them
# from the ensemble's weights (conformal and calibrated also need calibration data).
FROM_ENSEMBLE_ALONE = ("ours", "mean", "partial")


def build_uncertain_model(system: ControlAffineSystem, cfg: BoundsConfig, ensemble=None) -> UncertainModel:
    """The :class:`UncertainModel` for ``cfg`` on ``system`` (``ensemble``: an already loaded one).

    Every learned kind gets the system's kinematic rows (``xdot_i = x_j``) imposed exactly. The kinds of
    :data:`FROM_ENSEMBLE_ALONE` carry their ``origin`` (:class:`~robustreach.uncertainty.model.UncertainModel`).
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
    from dataclasses import asdict, replace

    from .kinematic import with_kinematic_rows
    model = with_kinematic_rows(kind.builder(system, cfg, ensemble), system)
    if cfg.kind not in FROM_ENSEMBLE_ALONE:
        return model
    bounds = {k: v for k, v in asdict(cfg).items() if k != "ensemble"}  # the weights travel, not a path
    return replace(model, origin={"ensemble": ensemble, "bounds": bounds, "system": system.describe()})


__all__ = ["BoundsConfig", "build_uncertain_model", "known_kinds", "learned_kinds", "bounds_kind"]
