"""The gymnasium study where no grid can go (6-D and up): neural sample-and-hold sets for ours and mean dynamics.

Each set is a held neural fit of the discrete-time robust value (``ValueTrainingConfig.hold = dt``: the
plant holds each action for ``dt``), its level raised until worst-case held-control rollouts on the
learned model, under the filter's own best held control, avoid the failure set for ``certify_holds`` holds
from every tested start above it (:func:`~robustreach.grid.discrete_certify.certify_sample_and_hold`,
empirical; the starts are uniform in the fitted set: :mod:`robustreach.filter.neural_hold_level`), and
filtered by the one-hold look-ahead on the neural value itself (:class:`~robustreach.filter.neural_held.NeuralHeldStep`).
The checkpoints keep the ensemble's own weights (:mod:`robustreach.neural.ensemble_fields`), not a table.
"""
from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import torch

from ..filter.neural_hold_level import certify_held_neural
from .common import device_arguments
from .gym_config import GymStudyConfig

# set name -> (bound kind, checkpoint file, filter name in metrics.json)
NEURAL_SETS = {"ours_neural": ("ours", "robust_neural.ckpt", "ours_neural_filter"),
               "mean_neural": ("mean", "mean_neural.ckpt", "mean_filter")}


def neural_sets(models: dict, system, cfg: GymStudyConfig, dt: float, out: Path, metrics: dict, lap, log):
    """``(values, filters)`` of ours and mean dynamics by the held neural fit (module docstring); writes their
    checkpoints into ``out`` and each certificate into ``metrics["neural"][set]``; ``lap(name, since)``
    records a stage's wall time."""
    from ..neural.fit import fit_value

    training = replace(cfg.value, hold=dt)
    horizon = cfg.holds * dt
    values, filters = {}, {}
    metrics["neural"] = {}
    for name, (kind, file, filter_name) in NEURAL_SETS.items():
        started = time.perf_counter()
        neural = fit_value(models[kind], system, horizon, training, trainer_kwargs=device_arguments(cfg.trainer),
                           system=system.describe())
        cert, filt, record = certify_held_neural(neural, models[kind], dt, system.failure, cfg.certify_samples,
                                                 cfg.certify_holds or cfg.holds, cfg.seed, cfg.controls_per_axis,
                                                 cfg.substeps)
        neural.save(out / file)
        values[name], filters[filter_name] = neural, filt
        metrics["neural"][name] = {**record, "train_time_s": neural.info.get("train_time_s"),
                                   "wall_s": time.perf_counter() - started,
                                   "filter": "one-hold look-ahead on the neural value (gradient-sign adversary)"}
        log(f"{name}: held neural fit over {cfg.holds} holds; {cert.describe()}")
        lap(f"{name}_s", started)
    return values, filters


def share_points(system, count: int, seed: int) -> torch.Tensor:
    """Uniform states of the domain at which the sets' shares of the box are measured."""
    return system.domain.sample(count, generator=torch.Generator().manual_seed(seed + 11))


__all__ = ["NEURAL_SETS", "neural_sets", "share_points"]
