"""The gymnasium study where no grid can go (6-D and up): neural sample-and-hold sets for ours and mean dynamics.

Each set is a held neural fit of the discrete-time robust value (``ValueTrainingConfig.hold = dt``: the
plant holds each action for ``dt``), its level raised until worst-case held-control rollouts on the
learned model, under the filter's own best held control, avoid the failure set for ``certify_holds`` holds
from every tested start above it (:func:`~robustreach.grid.discrete_certify.certify_sample_and_hold`,
empirical; the starts are uniform in the fitted set, :func:`starts_in_set`), and filtered by the one-hold look-ahead on the neural value itself
(:class:`~robustreach.filter.neural_held.NeuralHeldStep`). The checkpoints keep the ensemble's own weights
(:mod:`robustreach.neural.ensemble_fields`), not a table.
"""
from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import torch

from ..filter.discrete import DiscreteSafetyFilter
from ..grid.discrete_boxes import candidate_controls
from .common import device_arguments
from .gym_config import GymStudyConfig

# set name -> (bound kind, checkpoint file, filter name in metrics.json)
NEURAL_SETS = {"ours_neural": ("ours", "robust_neural.ckpt", "ours_neural_filter"),
               "mean_neural": ("mean", "mean_neural.ckpt", "mean_filter")}


def neural_sets(models: dict, system, cfg: GymStudyConfig, dt: float, out: Path, metrics: dict, lap, log):
    """``(values, filters)`` of ours and mean dynamics by the held neural fit (module docstring); writes their
    checkpoints into ``out`` and each certificate into ``metrics["neural"][set]``; ``lap(name, since)``
    records a stage's wall time."""
    from ..grid.discrete_certify import certify_sample_and_hold
    from ..neural.fit import fit_value

    candidates = candidate_controls(system.controls, cfg.controls_per_axis).numpy()
    training = replace(cfg.value, hold=dt)
    horizon = cfg.holds * dt
    values, filters = {}, {}
    metrics["neural"] = {}
    for name, (kind, file, filter_name) in NEURAL_SETS.items():
        started = time.perf_counter()
        neural = fit_value(models[kind], system, horizon, training, trainer_kwargs=device_arguments(cfg.trainer),
                           system=system.describe())
        filt = DiscreteSafetyFilter(neural, outside="safe", dt=dt, candidates=candidates, substeps=cfg.substeps,
                                    model=models[kind])
        policy = lambda x, s=filt.step: torch.as_tensor(s.best(x.double().numpy())[0])  # noqa: E731
        starts, proposals = starts_in_set(neural, cfg.certify_samples, cfg.seed)
        cert = certify_sample_and_hold(neural, models[kind], dt, starts, steps=cfg.certify_holds or cfg.holds,
                                       substeps=cfg.substeps, require="failure", failure=system.failure,
                                       policy=policy, seed=cfg.seed)
        neural.level = cert.level
        # Add the certificate to what the fit recorded of the hold (dt, holds, controls, sub-steps), not replace it.
        neural.info["sample_and_hold"] = {**neural.info.get("sample_and_hold", {}), "dt": dt,
                                          "certificate": cert.describe(), "certified": cert.certified}
        neural.save(out / file)
        values[name], filters[filter_name] = neural, filt
        metrics["neural"][name] = {"certificate": cert.describe(), "level": cert.level, "certified": cert.certified,
                                   "levels": cert.levels, "starts_above": cert.starts_above, "refuted": cert.refuted,
                                   "certify_starts": int(starts.shape[0]), "certify_proposals": proposals,
                                   "train_time_s": neural.info.get("train_time_s"), "wall_s": time.perf_counter() - started,
                                   "filter": "one-hold look-ahead on the neural value (gradient-sign adversary)"}
        log(f"{name}: held neural fit over {cfg.holds} holds; {cert.describe()}")
        lap(f"{name}_s", started)
    return values, filters


def share_points(system, count: int, seed: int) -> torch.Tensor:
    """Uniform states of the domain at which the sets' shares of the box are measured."""
    return system.domain.sample(count, generator=torch.Generator().manual_seed(seed + 11))


__all__ = ["NEURAL_SETS", "neural_sets", "share_points"]


def starts_in_set(value, count: int, seed: int, batch: int = 100_000,
                  max_proposals: int = 20_000_000) -> tuple[torch.Tensor, int]:
    """Up to ``count`` states uniform in ``{V > value.level}`` (uniform box proposals, kept where inside) and
    the number of proposals drawn.

    A set of 0.1-0.3% of the box (the double pendulum's) leaves 2-6 of 2,000 uniform box states inside,
    too few for the certificate to say anything; uniform states of the set itself are a uniform sample of
    what the level has to certify. Stops at ``max_proposals`` with what it found (possibly none).
    """
    gen = torch.Generator().manual_seed(seed + 29)
    lo, hi = (torch.as_tensor(b, dtype=torch.float64) for b in value.solved_box())
    found, drawn, kept = [], 0, 0
    while kept < count and drawn < max_proposals:
        x = lo + (hi - lo) * torch.rand(batch, len(lo), generator=gen, dtype=torch.float64)
        inside = x[value.value(x.float()).double() > value.level]
        found.append(inside)
        drawn, kept = drawn + batch, kept + inside.shape[0]
    return torch.cat(found)[:count], drawn

