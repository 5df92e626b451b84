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


def held_set(model, system, cfg: GymStudyConfig, dt: float, reference=None):
    """``(value, filter, record)``: one held neural fit of ``model`` over ``cfg.fit_holds`` holds, its level certified
    for ``cfg.certify_holds`` holds (0: the fit's own horizon, where the certificate's policy reads the value at
    the time-to-go left, the strategy a finite-horizon value promises; beyond it, as the double pendulum's 5 s
    episode over a 1 s value, the filter's own look-ahead at the horizon). ``reference``: a value the fit
    validates against (the cart-pole's discrete-time grid)."""
    from ..neural.fit import fit_value

    holds = cfg.certify_holds or cfg.fit_holds
    neural = fit_value(model, system, cfg.fit_holds * dt, replace(cfg.value, hold=dt), reference=reference,
                       trainer_kwargs=device_arguments(cfg.trainer), system=system.describe())
    cert, filt, record = certify_held_neural(neural, model, dt, system.failure, cfg.certify_samples, holds, cfg.seed,
                                             cfg.controls_per_axis, cfg.substeps, time_varying=holds <= cfg.fit_holds)
    record = {**record, "train_time_s": neural.info.get("train_time_s"), "fit_holds": cfg.fit_holds,
              "filter": "one-hold look-ahead on the neural value (gradient-sign adversary)"}
    return neural, filt, record


def neural_sets(models: dict, system, cfg: GymStudyConfig, dt: float, out: Path, metrics: dict, lap, log):
    """``(values, filters)`` of ours and mean dynamics by the held neural fit (module docstring); writes their
    checkpoints into ``out`` and each certificate into ``metrics["neural"][set]``; ``lap(name, since)``
    records a stage's wall time."""
    values, filters = {}, {}
    metrics["neural"] = {}
    for name, (kind, file, filter_name) in NEURAL_SETS.items():
        started = time.perf_counter()
        neural, filt, record = held_set(models[kind], system, cfg, dt)
        neural.save(out / file)
        values[name], filters[filter_name] = neural, filt
        metrics["neural"][name] = {**record, "wall_s": time.perf_counter() - started}
        log(f"{name}: held neural fit over {cfg.fit_holds} holds; {record['certificate']}")
        lap(f"{name}_s", started)
    return values, filters


def share_points(system, count: int, seed: int) -> torch.Tensor:
    """Uniform states of the domain at which the sets' shares of the box are measured."""
    return system.domain.sample(count, generator=torch.Generator().manual_seed(seed + 11))


def certified_invariance(metrics: dict) -> dict[str, float | None]:
    """``{filter name: one-step violations}`` that the held certificates in ``metrics["neural"]`` already measured
    (the cart-pole's held row: one record for ``ours_neural_filter``; the no-grid study: one a set), so the
    study's invariance figure does not measure the same filter twice."""
    neural = metrics.get("neural") or {}
    records = ({"ours_neural": neural} if "invariance_states" in neural
               else {k: r for k, r in neural.items() if k in NEURAL_SETS and isinstance(r, dict)})
    return {NEURAL_SETS[k][2]: r["one_step_violations"] for k, r in records.items() if r.get("invariance_states")}


__all__ = ["NEURAL_SETS", "certified_invariance", "held_set", "neural_sets", "share_points"]
