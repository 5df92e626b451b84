"""Does the realised model error lie inside the bounds? (the premise of the paper's safety lemma)."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..data.dataset import TransitionDataset
from .model import UncertainModel


@dataclass(frozen=True)
class CoverageReport:
    """Shares of samples whose error ``xdot - f1bar - f2bar u`` lies within ``D1 + D2 |u|``."""

    per_component: list[float]
    all_components: float
    samples: int
    model: str

    def __str__(self) -> str:
        comps = ", ".join(f"x{i}: {c:.1%}" for i, c in enumerate(self.per_component))
        return f"coverage of {self.model!r} bounds on {self.samples} samples: {comps}; all at once: {self.all_components:.1%}"


@torch.no_grad()
def coverage_report(model: UncertainModel, data: TransitionDataset, rtol: float = 1e-5) -> CoverageReport:
    """Per state component, the share of held-out samples whose realised error is inside the bounds.

    The reachable error of the uncertain model at ``(x, u)`` is the box ``|e_i| <= D1_i + sum_j D2_ij |u_j|``;
    ``rtol`` (relative to ``|xdot|``) absorbs float rounding, so exact labels of an exact model count as covered.
    """
    x = torch.as_tensor(data.states)
    u = torch.as_tensor(data.controls)
    f = model.fields(x)
    err = torch.as_tensor(data.derivatives) - f.f1 - torch.einsum("bnm,bm->bn", f.f2, u)
    width = f.D1 + torch.einsum("bnm,bm->bn", f.D2, u.abs()) + rtol * (1 + torch.as_tensor(data.derivatives).abs())
    inside = err.abs() <= width
    return CoverageReport(inside.float().mean(0).tolist(), float(inside.all(1).float().mean()), len(data), model.name)
