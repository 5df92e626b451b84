"""Uncertainty bounds: ensemble spread (ours), zero (mean dynamics), split conformal, partial game.

Every builder returns an :class:`UncertainModel`; the solvers never learn where the bounds came from.
"""
from __future__ import annotations

import math
from typing import Protocol

import numpy as np
import torch
from torch import Tensor

from ..arrays import is_tensor, namespace
from ..errors import ConfigError
from ..systems.base import ControlAffineSystem, ControlBox, StateDomain
from .model import ModelFields, UncertainModel


class EnsembleLike(Protocol):
    """What the bounds need from a learned ensemble (physical units, batched)."""

    def nominal(self, x: Tensor) -> tuple[Tensor, Tensor]: ...  # f1bar (B, n), f2bar (B, n, m)

    def std(self, x: Tensor) -> tuple[Tensor, Tensor]: ...  # sigma1 (B, n), sigma2 (B, n, m)


def _moments(ensemble: EnsembleLike, x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Mean and std of the members in one pass when the ensemble offers it (EnsembleModule.moments)."""
    if hasattr(ensemble, "moments"):
        return ensemble.moments(x)
    return (*ensemble.nominal(x), *ensemble.std(x))


def _input_dims(ensemble: EnsembleLike) -> tuple[int, ...] | None:
    """The state dims the ensemble's nets see (all when it does not say), so grids evaluate it once per
    distinct combination of them."""
    dims = getattr(ensemble, "input_dims", None)
    return None if dims is None else tuple(int(i) for i in dims)


def ensemble_bounds(ensemble: EnsembleLike, controls: ControlBox, domain: StateDomain,
                    alpha: float = 3.0, gamma: float = 3.0) -> UncertainModel:
    """Ours: ``D1 = alpha * std_k NN1^k``, ``D2 = gamma * std_k NN2^k`` (state-dependent)."""
    if alpha < 0 or gamma < 0:
        raise ValueError(f"alpha and gamma must be non-negative, got alpha={alpha}, gamma={gamma}")

    def fields(x: Tensor) -> ModelFields:
        f1, f2, s1, s2 = _moments(ensemble, x)
        return ModelFields(f1, f2, alpha * s1, gamma * s2)

    return UncertainModel(fields, controls, domain, "ours", {"alpha": alpha, "gamma": gamma}, _input_dims(ensemble))


def mean_dynamics(ensemble: EnsembleLike, controls: ControlBox, domain: StateDomain) -> UncertainModel:
    """Baseline 1: the ensemble mean with no uncertainty."""
    def fields(x: Tensor) -> ModelFields:
        f1, f2 = ensemble.nominal(x)
        xp = namespace(f1)  # torch, or numpy for a numpy ensemble (EnsembleFields' one-state path)
        return ModelFields(f1, f2, xp.zeros_like(f1), xp.zeros_like(f2))

    return UncertainModel(fields, controls, domain, "mean", {}, _input_dims(ensemble))


def conformal_quantile(scores: Tensor, coverage: float) -> Tensor:
    """Split-conformal quantile along dim 0 with the finite-sample correction ``ceil((n+1) q) / n``.

    Returns ``inf`` when there are too few calibration samples for the requested coverage.
    """
    if not 0 < coverage < 1:
        raise ValueError(f"coverage must lie in (0, 1), got {coverage}")
    n = scores.shape[0]
    rank = math.ceil((n + 1) * coverage)
    if rank > n:
        return torch.full(scores.shape[1:], math.inf, dtype=scores.dtype)
    return torch.sort(scores, dim=0).values[rank - 1]


def conformal_bounds(ensemble: EnsembleLike, truth: ControlAffineSystem, calibration_states: Tensor,
                     coverage: float = 0.95) -> UncertainModel:
    """Baseline 2: state-independent boxes from split conformal prediction.

    ``D1_i``, ``D2_ij`` are the conformal quantiles of ``|f1bar - f1|`` and ``|f2bar - f2|`` on held-out
    calibration states. It needs the true decomposition ``f1, f2``: a simulation-only baseline, refused
    for a system whose dynamics are unknown (a declared system; use ``calibrated`` bounds there, which
    calibrate on realised errors from data).
    """
    if not getattr(truth, "known_dynamics", True):
        raise ConfigError(f"conformal bounds (B2) need the true f1, f2 of the plant; system {truth.name!r} is "
                         "declared with unknown dynamics: use kind 'calibrated' (calibrated on realised errors from data)")
    with torch.no_grad():
        f1bar, f2bar = ensemble.nominal(calibration_states)
        q1 = conformal_quantile((f1bar - truth.f1(calibration_states)).abs(), coverage)
        q2 = conformal_quantile((f2bar - truth.f2(calibration_states)).abs(), coverage)

    def fields(x: Tensor) -> ModelFields:
        f1, f2 = ensemble.nominal(x)
        return ModelFields(f1, f2, q1.to(f1).expand_as(f1), q2.to(f2).expand_as(f2))

    return UncertainModel(fields, truth.controls, truth.domain, "conformal",
                          {"coverage": coverage, "calibration_samples": int(calibration_states.shape[0]),
                           "D1": q1.tolist(), "D2": q2.tolist()}, _input_dims(ensemble))


def partial_game(model: UncertainModel) -> UncertainModel:
    """Baseline 3: replace ``d2 u`` by a control-independent ``d3``, ``|d3_i| <= sum_j max|u_j| D2_ij``.

    That is the full game with ``D1 + D3`` and ``D2 = 0``; it is never less conservative than ``model``.
    """
    reach_np = np.maximum(np.abs(model.controls.lo), np.abs(model.controls.hi))
    reach = torch.as_tensor(reach_np)

    def fields(x: Tensor) -> ModelFields:
        f = model.fields_fn(x)
        if not is_tensor(f.D2):  # a numpy model's fields (EnsembleFields' one-state path)
            return ModelFields(f.f1, f.f2, f.D1 + (f.D2 * reach_np).sum(-1), np.zeros_like(f.D2))
        D3 = (f.D2 * reach.to(f.D2)).sum(-1)
        return ModelFields(f.f1, f.f2, f.D1 + D3, torch.zeros_like(f.D2))

    return model.with_fields(fields, "partial", {**(model.info or {}), "from": model.name})
