"""The TurtleBot study's calibrated row: held-out recordings, the calibrated bounds, coverage on held-out runs.

Three sets of recordings besides the training runs, each from its own seed so none shares a sample
with the training data (checked row by row when the bounds are built):

- ``calibration``: runs recorded like the training runs (``cfg.data``, seed + 20,000; labels below): the
  calibration distribution, on which the conformal guarantee holds;
- ``heldout``: another such set (seed + 10,000), on which coverage is measured (in distribution);
- ``off``: runs whose set points are held 2 s and that start at yaw rates up to 1 rad/s (seed + 30,000),
  closer to what a safety controller does (full set points held long): coverage is not promised there;
- ``exact``: the ``heldout`` runs recorded without pose noise (a simulation-only diagnostic).

The labels are finite differences of noisy poses, as on hardware, so the realised error that the
bounds must cover includes that measurement noise (and the vehicle's yaw-rate process noise): the
calibration cannot tell either from model error. ``exact`` shows how much of the error is pose noise.
So all four sets take central-difference labels over ``cfg.calibration_label_window`` samples each side
within one held set point (the training runs keep ``cfg.data.label_window``): 4x less pose noise on a
label at a window of 2, and the calibration distribution (whose labels the guarantee is about) is
defined with them.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

from ..data import TransitionDataset, collect_trajectories
from ..systems import ControlAffineSystem
from ..uncertainty.coverage import coverage_table
from ..uncertainty.model import UncertainModel
from .turtlebot_config import TurtleBotStudyConfig

CALIBRATION_SEED, HELDOUT_SEED, OFF_SEED = 20_000, 10_000, 30_000
IN_DISTRIBUTION = "runs like training (in distribution)"
OFF_DISTRIBUTION = "2 s set-point holds, start |omega| <= 1 rad/s (off distribution)"
EXACT_POSES = "runs like training without pose noise (simulation-only diagnostic)"


@dataclass(frozen=True)
class HeldOutRuns:
    """The calibration runs and the three held-out coverage sets."""

    calibration: TransitionDataset
    heldout: TransitionDataset
    off: TransitionDataset
    exact: TransitionDataset


def record_held_out(vehicle: ControlAffineSystem, cfg: TurtleBotStudyConfig) -> HeldOutRuns:
    """Record the calibration and coverage runs (seeds offset from ``cfg.data.seed``; see the module doc)."""
    d = replace(cfg.data, label_window=cfg.calibration_label_window)
    runs = cfg.calibration_trajectories
    calibration = collect_trajectories(vehicle, replace(d, trajectories=runs, seed=d.seed + CALIBRATION_SEED))
    heldout = collect_trajectories(vehicle, replace(d, trajectories=runs, seed=d.seed + HELDOUT_SEED))
    exact = collect_trajectories(vehicle, replace(d, trajectories=runs, seed=d.seed + HELDOUT_SEED,
                                                  state_noise_std=0.0))
    off = collect_trajectories(vehicle, replace(d, trajectories=runs, seed=d.seed + OFF_SEED,
                                                hold_steps=max(1, round(2.0 / d.dt)), start_omega=1.0))
    return HeldOutRuns(calibration, heldout, off, exact)


def calibrated_model(ensemble, vehicle: ControlAffineSystem, runs: HeldOutRuns, training: TransitionDataset,
                     cfg: TurtleBotStudyConfig) -> UncertainModel:
    """The ``calibrated`` bounds at ``cfg.calibration_level`` from ``runs.calibration``; an overlap with
    ``training`` (all recorded training runs, validation split included) is refused. The check is row by row,
    so when the calibration labels differ from the training labels (another window puts them at other
    states) the training runs are labelled again like the calibration runs first: a shared run then shares
    its rows."""
    from ..uncertainty.calibrated import calibrated_bounds

    if cfg.calibration_label_window != cfg.data.label_window:
        training = collect_trajectories(vehicle, replace(cfg.data, label_window=cfg.calibration_label_window))
    seed = cfg.data.seed + CALIBRATION_SEED
    return calibrated_bounds(ensemble, vehicle, runs.calibration, cfg.calibration_level, training=training,
                             floor_rule=cfg.calibration_floor_rule,
                             description=f"{runs.calibration.meta['trajectories']} recorded runs like the training "
                                         f"runs, seed {seed} ({len(runs.calibration)} samples)",
                             training_description="study's recorded training runs, validation split included")


def coverage_metrics(models: dict[str, UncertainModel], runs: HeldOutRuns) -> dict:
    """Per-component and joint coverage of each model on the held-out sets (Clopper-Pearson intervals)."""
    return coverage_table(models, {IN_DISTRIBUTION: runs.heldout, OFF_DISTRIBUTION: runs.off,
                                   EXACT_POSES: runs.exact})


__all__ = [
    "CALIBRATION_SEED",
    "EXACT_POSES",
    "HELDOUT_SEED",
    "IN_DISTRIBUTION",
    "OFF_DISTRIBUTION",
    "OFF_SEED",
    "HeldOutRuns",
    "calibrated_model",
    "coverage_metrics",
    "record_held_out",
]
