"""A synthetic uncertain model: a known system with state-dependent uncertainty boxes.

For tests and benchmarks of the solvers on a robust problem before (or without) a learnt ensemble:
the nominal fields are the system's own, and the half-widths grow with the distance from the domain
centre in chosen dims, like an ensemble's disagreement grows away from the data.
"""
from __future__ import annotations

import torch
from torch import Tensor

from ..systems.base import ControlAffineSystem
from ..uncertainty.model import ModelFields, UncertainModel


def synthetic_robust_model(system: ControlAffineSystem, d1: float = 0.5, d2: float = 0.5, grow_dim: int = -1,
                           base: float = 0.2) -> UncertainModel:
    """``D1 = d1 * w(x)`` on the last state dim, ``D2 = d2 * w(x) * |f2|``, ``w = base + |x_g| / half-width``.

    ``w`` grows linearly with ``|x[grow_dim]|`` (for the pendulum: with ``|thetadot|``), from ``base``
    at the centre to ``base + 1`` at the domain edge.
    """
    lo, hi = system.domain.lo[grow_dim], system.domain.hi[grow_dim]
    centre, half = (lo + hi) / 2, (hi - lo) / 2

    def fields(x: Tensor) -> ModelFields:
        f1, f2 = system.f1(x), system.f2(x)
        w = base + (x[:, grow_dim] - centre).abs() / half
        D1 = torch.zeros_like(f1)
        D1[:, -1] = d1 * w
        D2 = d2 * w[:, None, None] * f2.abs()
        return ModelFields(f1, f2, D1, D2)

    return UncertainModel(fields, system.controls, system.domain, "synthetic",
                          {"system": system.describe(), "d1": d1, "d2": d2, "base": base})
